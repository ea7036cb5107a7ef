"""The depth error by distance band under its former path: :mod:`dgbev_warp.pipeline.depth_error` holds it."""
from dgbev_warp.pipeline.depth_error import *  # noqa: F401,F403
