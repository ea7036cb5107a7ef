"""The rig report under its former path: :mod:`dgbev_warp.rigs.report` holds it."""
from dgbev_warp.rigs.report import *  # noqa: F401,F403
from dgbev_warp.rigs.report import main  # noqa: F401
