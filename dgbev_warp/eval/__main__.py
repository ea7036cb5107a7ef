"""``python -m dgbev_warp.eval CKPT --rig RIG [--samples N]``: :mod:`dgbev_warp.eval.cli`."""
import sys

from dgbev_warp.eval.cli import main

sys.exit(main())
