"""A rig's training settings under their former path: :mod:`dgbev_warp.rigs.settings` holds them."""
from dgbev_warp.constants import DEFAULT_F_REF, REFERENCE_WIDTH  # noqa: F401
from dgbev_warp.rigs.settings import *  # noqa: F401,F403
from dgbev_warp.rigs.settings import _cams, _name  # noqa: F401
