"""The batch builder under its former path: :mod:`dgbev_warp.pipeline.batch` holds it."""
from dgbev_warp.pipeline.batch import *  # noqa: F401,F403
