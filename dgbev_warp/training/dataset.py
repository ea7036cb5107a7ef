"""The detection dataset under its former path: :mod:`dgbev_warp.pipeline.dataset` holds it."""
from dgbev_warp.pipeline.dataset import *  # noqa: F401,F403
