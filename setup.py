"""Packaging shim: the Warp kernels live in the top-level ``kernels/`` folder of the repository and ship inside the
wheel as ``dgbev_warp.kernels`` (a top-level import name ``kernels`` would collide with an existing PyPI package)."""
from setuptools import find_packages, setup

setup(
    packages=find_packages(include=["dgbev_warp", "dgbev_warp.*"]) + ["dgbev_warp.kernels"],
    package_dir={"dgbev_warp.kernels": "kernels"},
    # the built-in rig files and the example rigs (docs/rigs.md): get_rig reads them from the installed package
    package_data={"dgbev_warp.rigs": ["rig_files/*.yaml", "rig_files/examples/*.yaml"]},
)
