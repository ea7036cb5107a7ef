import importlib


def test_kernels_ship_inside_the_package():
    mod = importlib.import_module("dgbev_warp.kernels")
    assert mod.__name__ == "dgbev_warp.kernels"


def test_bev_grid_default_shape():
    from dgbev_warp.grid import BEVGrid

    assert BEVGrid().shape_zyx == (1, 128, 128)


def test_top_level_exports_the_ops():
    import dgbev_warp
    from dgbev_warp.ops.bev_pool import bev_pool_v2

    assert dgbev_warp.bev_pool_v2 is bev_pool_v2
    for name in dgbev_warp.__all__:
        assert getattr(dgbev_warp, name) is not None


def test_rig_files_are_package_data():
    """Every shipped rig file matches a package_data glob of setup.py, so a wheel carries it (get_rig reads the
    built-in rigs from the installed package)."""
    import ast
    from pathlib import Path, PurePosixPath

    root = Path(__file__).resolve().parents[1]
    call = next(n for n in ast.walk(ast.parse((root / "setup.py").read_text()))
                if isinstance(n, ast.Call) and getattr(n.func, "id", "") == "setup")
    package_data = ast.literal_eval(next(k.value for k in call.keywords if k.arg == "package_data"))
    globs = package_data["dgbev_warp.rigs"]
    pkg = root / "dgbev_warp" / "rigs"
    files = [p.relative_to(pkg).as_posix() for p in (pkg / "rig_files").rglob("*") if p.is_file()]
    assert {"rig_files/nuscenes.yaml", "rig_files/lyft.yaml", "rig_files/waymo.yaml"} <= set(files)
    assert any(f.startswith("rig_files/examples/") for f in files)
    def matches(f, g):  # setuptools' glob: '*' stays within one folder
        return len(PurePosixPath(f).parts) == len(PurePosixPath(g).parts) and PurePosixPath(f).match(g)

    for f in files:
        assert any(matches(f, g) for g in globs), f"{f} matches no package_data glob {globs}"
