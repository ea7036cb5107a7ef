"""The rig-file schema and loader under its former path: :mod:`dgbev_warp.rigs.file` holds them."""
from dgbev_warp.rigs.file import *  # noqa: F401,F403
from dgbev_warp.rigs.file import _Where  # noqa: F401
