"""The training augmentation under its former path: :mod:`dgbev_warp.pipeline.augment` holds it."""
from dgbev_warp.pipeline.augment import *  # noqa: F401,F403
