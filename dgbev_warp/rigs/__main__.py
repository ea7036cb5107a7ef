"""``python -m dgbev_warp.rigs show RIG [--against RIG] [--source RIG] [--png PATH]``: the rig report."""
import sys

from .report import main

sys.exit(main())
