"""The DG-BEV hooks under its former path: :mod:`dgbev_warp.pipeline.dg_hooks` holds it."""
from dgbev_warp.pipeline.dg_hooks import *  # noqa: F401,F403
