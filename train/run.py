#!/usr/bin/env python
"""Training entry point: ``python train/run.py --cfg lyft2nus [--method source_only|oracle|camconvs|dgbev] ...``.

See ``python train/run.py --help`` and README.md. Works under ``torchrun --nproc_per_node=K`` too.
"""
import sys

from dgbev_warp.training.cli import main

if __name__ == "__main__":
    sys.exit(main())
