"""Generated mutants (mutmut 3) on the modules a user's result flows through, a fixed random sample per module.

    python scripts/mutation.py [--work /tmp/dgbev-mutation] [--per-module 40] [--seed 39] [--only rig_file,...]
                               [--functions f,...] [--max-children 2] [--report docs/mutation_results.json]

Steps (docs/testing.md, "Generated mutants"):

1. copy the tracked and untracked-but-not-ignored files of this tree to ``--work`` (the tree itself is never
   edited) and write mutmut's configuration there (:data:`MODULES`, :data:`TESTS`);
2. ``mutmut run`` with a filter that matches nothing: mutmut writes every mutant of the listed files and runs the
   listed test files once with its trampolines, recording which tests reach which function (its coverage-based
   selection);
3. a sample of ``--per-module`` mutant names per module (``random.Random(seed)``; for ``table1`` only its
   aggregation functions :data:`TABLE1_AGGREGATION`), run with ``mutmut run NAMES``: each mutant runs only the tests
   that reached its function, with mutmut's CPU-time limit;
4. per module: mutants, killed (tests failed or timed out), survived, no covering test; the survivors' names and
   diffs (``mutmut show``) are written to the report for classification.
"""
from __future__ import annotations

import argparse
import json
import os
import random
import shutil
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

MODULES = {
    "rig_file": "dgbev_warp/rigs/file.py",
    "rig_settings": "dgbev_warp/rigs/settings.py",
    "visibility": "dgbev_warp/eval/visibility.py",
    "exports": "dgbev_warp/training/exports.py",
    "infer": "dgbev_warp/infer.py",
    "checkpoint": "dgbev_warp/training/checkpoint.py",
    "run_folder": "dgbev_warp/training/run_folder.py",
    "table1": "dgbev_warp/training/table1_report.py",
    "per_camera": "dgbev_warp/eval/per_camera.py",
    "depth_target": "dgbev_warp/model/depth_target.py",
    "center_decode": "dgbev_warp/model/center_decode.py",
    "dg_hooks": "dgbev_warp/pipeline/dg_hooks.py",
    "warp_runtime": "dgbev_warp/warp_runtime.py",
    "typed_fields": "dgbev_warp/typed_fields.py",
    "model_settings": "dgbev_warp/model/settings.py",
    "dg_settings": "dgbev_warp/dg/settings.py",
    "table_presets": "dgbev_warp/config/table_presets.py",
    "losses": "dgbev_warp/model/losses.py",
    "difl": "dgbev_warp/dg/difl.py",
    "grid": "dgbev_warp/grid.py",
    "mat3": "dgbev_warp/ops/mat3.py",
    "validate": "dgbev_warp/ops/validate.py",
    "bev_pool_v2": "dgbev_warp/ops/bev_pool_v2.py",
    "pool_plan": "dgbev_warp/ops/pool_plan.py",
    "view_transform": "dgbev_warp/model/view_transform.py",
    "camera_digest": "dgbev_warp/pipeline/camera_digest.py",
    "evaluate": "dgbev_warp/pipeline/evaluate.py",
    "plan_arrays": "dgbev_warp/ops/plan_arrays.py",
    "bev_pool": "dgbev_warp/ops/bev_pool.py",
    "frustum_plan": "dgbev_warp/ops/frustum_plan.py",
    "eager_pool": "dgbev_warp/ops/eager_pool.py",
    "forward_ad": "dgbev_warp/ops/forward_ad.py",
    "plan_use": "dgbev_warp/ops/plan_use.py",
    "graph_modes": "dgbev_warp/graph_modes.py",
    "dpa": "dgbev_warp/dg/dpa.py",
    "dg_homography": "dgbev_warp/dg/homography.py",
    "idd": "dgbev_warp/dg/idd.py",
    "eval_metrics": "dgbev_warp/eval/metrics.py",
    "eval_boxes": "dgbev_warp/eval/boxes.py",
    "devkit_reader": "dgbev_warp/data/formats/devkit_reader.py",
    "devkit_tables": "dgbev_warp/data/formats/devkit_tables.py",
    "waymo_reader": "dgbev_warp/data/formats/waymo_reader.py",
    "center_targets": "dgbev_warp/model/center_targets.py",
    "augment": "dgbev_warp/pipeline/augment.py",
    "batch": "dgbev_warp/pipeline/batch.py",  # (new modules last: the modules above keep their samples)
    "warp_perspective": "dgbev_warp/ops/warp_perspective.py",
    "frustum": "dgbev_warp/ops/frustum.py",
    "overrides": "dgbev_warp/config/overrides.py",
    "nds_star": "dgbev_warp/eval/nds_star.py",
    "depthnet": "dgbev_warp/model/depthnet.py",
    "cam_convs": "dgbev_warp/model/cam_convs.py",
    "center_head": "dgbev_warp/model/center_head.py",
    "detector": "dgbev_warp/model/detector.py",
    "synth_world": "dgbev_warp/data/synth/world.py",
    "synth_meshes": "dgbev_warp/data/synth/meshes.py",
}
# the Table 1 functions that aggregate finished cells into the tables (the runner's training loop is measured by its
# own end-to-end tests, too slow to run per mutant)
TABLE1_AGGREGATION = ("seed_spread", "spread_lines", "write_table", "_write", "_fmt", "collect_table", "_check_cell",
                      "_bands", "cell_curve")
TESTS = [
    "tests/test_rig_files.py", "tests/test_oracle_rig_files.py",
    "tests/test_eval_visibility.py", "tests/test_oracle_visibility_exports.py", "tests/test_per_camera.py",
    "tests/test_depth_target.py", "tests/test_oracle_depth_target_batch.py", "tests/test_oracle_depth_bands_heatmap.py",
    "tests/test_checkpoint.py", "tests/test_oracle_run_records.py", "tests/test_run_folder.py",
    "tests/test_oracle_user_entry_points.py", "tests/test_table1_state_files.py",
    "tests/test_oracle_refusals_and_edges.py",
    "tests/test_model_center.py", "tests/test_oracle_decoding.py", "tests/test_oracle_batch_dg.py", "tests/test_difl.py",
    "tests/test_idd.py", "tests/test_dpa.py",
    "tests/test_warp_runtime.py", "tests/test_bev_pool.py", "tests/test_bev_pool_v2.py",
    "tests/test_config.py", "tests/test_config_compat.py", "tests/test_config_sections.py",
    "tests/test_oracle_config_typing.py", "tests/test_stored_layout.py", "tests/test_table1_runner.py",
    "tests/test_model_detector.py", "tests/test_table_presets.py", "tests/test_settings_edges.py",
    "tests/test_cpu_parts.py", "tests/test_model_losses.py", "tests/test_joints_batch.py",
    "tests/test_hostile_pool_ops.py", "tests/test_pool_plan_safety.py", "tests/test_bev_pool_cuda_graph.py",
    "tests/test_pool_locality.py", "tests/test_pool_plan_host_reads.py", "tests/test_frustum_plan.py",
    "tests/test_second_order_gradients.py", "tests/test_forward_ad_and_transforms.py", "tests/test_plan_serialization.py",
    "tests/test_mat3.py", "tests/test_warp_perspective.py", "tests/test_frustum.py",
    "tests/test_model_view_transform.py", "tests/test_camera_digest.py", "tests/test_pipeline_layer.py",
    "tests/test_traced_graphs.py",
    "tests/test_joints_dlt.py", "tests/test_oracle_aug_ranges.py", "tests/test_oracle_augmentation_points.py",
    "tests/test_eval_attributes.py", "tests/test_eval_devkit_parity.py", "tests/test_eval_heading.py",
    "tests/test_eval_metrics.py", "tests/test_hostile_eval_infer.py", "tests/test_joints_eval.py",
    "tests/test_oracle_nds.py", "tests/test_graph_modes.py",
    "tests/test_formats_lyft.py", "tests/test_formats_nuscenes.py", "tests/test_formats_waymo.py",
    "tests/test_reader_hostile_tables.py", "tests/test_oracle_reader_ego_poses.py", "tests/test_synth_devkits.py",
    "tests/test_augment.py", "tests/test_augment_heading.py", "tests/test_hostile_rig_files.py",
    "tests/test_model_cam_convs.py", "tests/test_model_modules.py", "tests/test_model_heading_frame.py",
    "tests/test_model_resnet.py", "tests/test_pipeline_overfit.py",
    "tests/test_synth_world.py", "tests/test_synth_meshes.py", "tests/test_synth_render.py",
]


# mutmut's exit codes (mutmut.stats.status_by_exit_code; importing mutmut here would read this tree's config)
STATUS = {1: "killed", 3: "killed", 0: "survived", 5: "no tests", 33: "no tests", 34: "skipped", 36: "timeout",
          37: "caught by type check", -24: "timeout", 24: "timeout", 152: "timeout", 255: "timeout", -11: "segfault",
          -9: "segfault", None: "not checked"}


def _copy_tree(work: Path) -> None:
    if work.exists():
        shutil.rmtree(work)
    work.mkdir(parents=True)
    files = subprocess.run(["git", "ls-files", "-co", "--exclude-standard", "-z"], cwd=ROOT, check=True,
                           capture_output=True).stdout.decode().split("\0")
    for f in files:
        src = ROOT / f
        if not f or src.is_symlink() or not src.is_file():
            continue  # the dgbev_warp/kernels link is made below
        dst = work / f
        dst.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(src, dst)
    (work / "dgbev_warp" / "kernels").symlink_to("../kernels")
    cfg = {
        "source_paths": ["dgbev_warp"],
        "only_mutate": list(MODULES.values()),
        "also_copy": ["kernels", "docs", "README.md", "scripts", "train"],
        # (torch.compile cannot trace through mutmut's trampolines in the geometry ops: those two tests are left out)
        "pytest_add_cli_args": ["-p", "no:cacheprovider", "-q",
                                "--deselect", "tests/test_warp_perspective.py::test_torch_compile",
                                "--deselect", "tests/test_frustum.py::test_torch_compile"],
        "pytest_add_cli_args_test_selection": TESTS,
        "process_isolation": "forkserver",  # torch is not fork-safe after the stats run
    }
    lines = ["", "[tool.mutmut]"] + [f"{k} = {json.dumps(v)}" for k, v in cfg.items()]
    with open(work / "pyproject.toml", "a") as f:
        f.write("\n".join(lines) + "\n")


def _mutmut(work: Path, *args: str, check: bool = True, log=None) -> subprocess.CompletedProcess:
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
    r = subprocess.run([sys.executable, "-m", "mutmut", *args], cwd=work, env=env, text=True, capture_output=True)
    if log is not None:
        log.write(r.stdout + r.stderr)
    if check and r.returncode != 0:
        raise SystemExit(f"mutmut {' '.join(args[:3])} failed ({r.returncode}):\n{(r.stdout + r.stderr)[-3000:]}")
    return r


def _names(work: Path, module_file: str) -> list[str]:
    meta = work / "mutants" / (module_file + ".meta")
    return sorted(json.loads(meta.read_text())["exit_code_by_key"])


def _function(name: str) -> str:
    """``pkg.mod.x_func__mutmut_3`` / ``pkg.mod.xǁClassǁmethod__mutmut_3`` -> ``func`` / ``Class.method``."""
    last = name.rsplit(".", 1)[1].rsplit("__mutmut_", 1)[0]
    return last[2:] if last.startswith("x_") else last.lstrip("x").strip("ǁ").replace("ǁ", ".")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--work", type=Path, default=Path("/tmp/dgbev-mutation"))
    p.add_argument("--per-module", type=int, default=40)
    p.add_argument("--seed", type=int, default=39)
    p.add_argument("--only", default="", help="comma-separated module keys of MODULES (default: all)")
    p.add_argument("--functions", default="",
                   help="comma-separated function names (as in the mutant names, e.g. derive_runs or "
                        "PoolPlan._runs): sample the --only modules' mutants of these functions only")
    p.add_argument("--max-children", type=int, default=2)
    p.add_argument("--report", type=Path, default=None, help="JSON report (default: WORK/mutation_report.json)")
    p.add_argument("--reuse", action="store_true", help="keep WORK's mutants and stats from an earlier run")
    a = p.parse_args(argv)
    only = [m for m in a.only.split(",") if m] or list(MODULES)
    functions = {f for f in a.functions.split(",") if f}
    t0 = time.time()
    work = a.work.resolve()
    log = open(work.parent / (work.name + ".log"), "w") if work.parent.is_dir() else None
    if not a.reuse:
        _copy_tree(work)
        # mutmut copies no symlinks: the kernels package link of the mutated copy, made before mutmut copies the rest
        (work / "mutants" / "dgbev_warp").mkdir(parents=True)
        (work / "mutants" / "dgbev_warp" / "kernels").symlink_to("../kernels")
        # generation and the stats run; the filter matches no mutant, so nothing else runs (mutmut then exits 1)
        r = _mutmut(work, "run", "--max-children", str(a.max_children), "__no_mutant_matches_this__", check=False,
                    log=log)
        if not (work / "mutants" / "mutmut-stats.json").is_file():  # a failing test, or a broken copy
            raise SystemExit(f"mutmut's stats run failed:\n{(r.stdout + r.stderr)[-3000:]}")
    t_stats = time.time() - t0
    rng = random.Random(a.seed)
    sample: dict[str, list[str]] = {}
    totals = {}
    for key in MODULES:  # every module draws in the same order whatever --only says: the same sample each time
        names = _names(work, MODULES[key])
        if key == "table1":
            names = [n for n in names if _function(n) in TABLE1_AGGREGATION]
        totals[key] = len(names)
        pick = sorted(rng.sample(names, min(a.per_module, len(names))))
        if key in only and functions:  # (a draw of its own, so that the other modules' samples stay the same)
            names = [n for n in names if _function(n) in functions]
            pick = sorted(random.Random(a.seed).sample(names, min(a.per_module, len(names))))
        if key in only:
            sample[key] = pick
    chosen = [n for v in sample.values() for n in v]
    if not chosen:
        raise SystemExit("no mutant sampled (--per-module 0?)")
    t1 = time.time()
    _mutmut(work, "run", "--max-children", str(a.max_children), *chosen, check=False, log=log)
    t_run = time.time() - t1
    report = {"date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), "seed": a.seed, "per_module": a.per_module,
              "functions": sorted(functions), "stats_and_generation_s": round(t_stats, 1), "mutant_run_s": round(t_run, 1), "modules": {}}
    for key, names in sample.items():
        meta = json.loads((work / "mutants" / (MODULES[key] + ".meta")).read_text())["exit_code_by_key"]
        status = {n: STATUS.get(meta.get(n), "suspicious") for n in names}
        rows = {"file": MODULES[key], "generated": totals[key], "sampled": len(names),
                "killed": sum(s in ("killed", "timeout", "segfault") for s in status.values()),
                "survived": [n for n, s in status.items() if s == "survived"],
                "no_tests": [n for n, s in status.items() if s == "no tests"],
                "other": {n: s for n, s in status.items() if s not in ("killed", "timeout", "segfault", "survived",
                                                                        "no tests")},
                "diffs": {}}
        for n in rows["survived"] + rows["no_tests"] + list(rows["other"]):
            rows["diffs"][n] = _mutmut(work, "show", n, check=False).stdout[-1500:]
        report["modules"][key] = rows
    out = a.report or work / "mutation_report.json"
    out.write_text(json.dumps(report, indent=1, ensure_ascii=False))
    print(f"{'module':14s} {'generated':>9s} {'sampled':>7s} {'killed':>6s} {'survived':>8s} {'no tests':>8s}")
    for key, r in report["modules"].items():
        print(f"{key:14s} {r['generated']:9d} {r['sampled']:7d} {r['killed']:6d} {len(r['survived']):8d} "
              f"{len(r['no_tests']):8d}")
    print(f"generation + stats {t_stats:.0f} s, mutants {t_run:.0f} s; report {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
