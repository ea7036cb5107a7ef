"""The rig types and resolution under their former path: :mod:`dgbev_warp.rigs` holds them."""
from dgbev_warp.rigs.registry import *  # noqa: F401,F403
from dgbev_warp.rigs.registry import _CACHE, _LIDAR_DIGEST_DEFAULTS  # noqa: F401
from dgbev_warp.rigs.rig import *  # noqa: F401,F403
from dgbev_warp.rigs.rig import _CAM_FORWARD_X  # noqa: F401
from dgbev_warp.constants import RIGS  # noqa: F401

if __name__ == "__main__":  # python -m dgbev_warp.data.synth.rigs show RIG: the report of dgbev_warp.rigs
    import sys

    from dgbev_warp.rigs.report import main

    sys.exit(main())
