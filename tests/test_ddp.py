"""Multi-process training with DDP on CPU (gloo): 2 processes == 1 process on the same global batch, identical
replicas, rank-0-only writing, resume with a different number of processes, and the reduce_mean loss normalisers."""
import datetime
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp

from dgbev_warp.model.losses import box_l1_loss, depth_loss, gaussian_focal_loss
from dgbev_warp.training.checkpoint import load_checkpoint
from dgbev_warp.training.cli import build_config, main, parse_args
from dgbev_warp.model.reduce import reduce_mean
from dgbev_warp.training.distributed import state_hash
from dgbev_warp.training.trainer import Trainer

REPO = Path(__file__).resolve().parents[1]
# Tiny world and model; the "step" schedule keeps the LR of the first 2 steps the same for a 2- and a 4-step run, so
# "2 steps, then resume to 4" and "4 steps straight" follow the same schedule.
TINY = ["data.synth_scenes=1", "data.synth_val_scenes=1", "data.synth_samples_per_scene=2", "data.synth_scale=0.05",
        "data.input_scale=0.125", "data.max_val_samples=1", "model.grid_xbound=-51.2,51.2,3.2",
        "model.grid_ybound=-51.2,51.2,3.2", "model.bev_channels=16", "model.context_channels=8",
        "model.backbone_width=8", "model.freeze_bn=true", "train.warmup_steps=1", "train.log_every=1",
        "train.schedule=step",
        # the detector's default neck, DepthNet, BEV-neck and head widths (cpu_smoke trains narrower ones), the model
        # the tolerances below were set on
        "model.neck_channels=0", "model.depthnet_channels=0", "model.bev_neck_channels=0", "model.head_channels=0"]


def cli_args(synth: Path, out: Path, *sets: str, extra=()) -> list[str]:
    args = ["--cfg", "cpu_smoke", "--device", "cpu", "--no-progress", "--no-eval", "--out", str(out)]
    for s in TINY + [f"data.synth_dir={synth}", *sets]:
        args += ["--set", s]
    return args + list(extra)


def assert_close_states(a: dict, b: dict, atol=3e-5, rtol=1e-4):
    assert a.keys() == b.keys()
    for k in a:
        assert torch.allclose(a[k].double(), b[k].double(), rtol=rtol, atol=atol), \
            f"{k}: max |diff| {(a[k].double() - b[k].double()).abs().max().item():.3g}"


pytestmark = pytest.mark.usefixtures("one_thread")


@pytest.fixture(scope="module")
def runs(tmp_path_factory, one_thread):
    """One 2-process DDP run (batch 1 per process, 2 steps) and one in-process run (batch 2, 4 steps straight)."""
    root = tmp_path_factory.mktemp("ddp")
    synth = root / "synth"
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(REPO)}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2",
           str(REPO / "train" / "run.py"), *cli_args(synth, root / "ddp", "train.steps=2", "train.batch_size=1")]
    proc = subprocess.run(cmd, cwd=root, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, f"torchrun failed ({proc.returncode}):\n{proc.stdout[-3000:]}\n{proc.stderr[-5000:]}"

    cfg = build_config(parse_args(cli_args(synth, root / "straight", "train.steps=4", "train.batch_size=2")))
    trainer = Trainer(cfg, root / "straight", log=lambda *a, **k: None)
    init = {k: v.detach().clone() for k, v in trainer.model.state_dict().items()}
    recs = [trainer.train_step() for _ in range(2)]
    at2 = {k: v.detach().clone() for k, v in trainer.model.state_dict().items()}
    grads_present = {n: p.grad is not None for n, p in trainer.model.named_parameters() if p.requires_grad}
    param_names = [n for n, _ in trainer.model.named_parameters()]
    recs += [trainer.train_step() for _ in range(2)]
    at4 = {k: v.detach().clone() for k, v in trainer.model.state_dict().items()}
    return {"root": root, "synth": synth, "ddp": root / "ddp", "init": init, "at2": at2, "at4": at4, "recs": recs,
            "grads_present": grads_present, "param_names": param_names}


def test_ddp_two_processes_equal_one_process_on_the_same_global_batch(runs):
    ck = load_checkpoint(runs["ddp"] / "checkpoints" / "last.pt")
    assert ck["step"] == 2 and ck["world_size"] == 2 and ck["global_batch"] == 2
    assert_close_states(ck["model"], runs["at2"])
    # and training did move the weights (the comparison is not between two copies of the initialisation)
    moved = max((ck["model"][k].double() - runs["init"][k].double()).abs().max().item()
                for k in ck["model"] if ck["model"][k].is_floating_point() and ck["model"][k].numel())
    assert moved > 1e-3
    # logged losses are the global-batch ones (averaged over ranks with global normalisers)
    log = [json.loads(line) for line in (runs["ddp"] / "train_log.jsonl").read_text().splitlines()]
    assert [r["step"] for r in log] == [1, 2]  # written once (rank 0), not once per rank
    for mine, ref in zip(log, runs["recs"][:2]):
        for k in ("total", "heatmap", "bbox", "depth", "loss_domain"):
            assert mine[k] == pytest.approx(ref[k], rel=1e-4, abs=1e-5), k


def test_ranks_hold_identical_weights_and_rank0_writes_the_checkpoint(runs):
    metrics = json.loads((runs["ddp"] / "metrics.json").read_text())
    hashes = metrics["replica_state_sha256"]
    assert metrics["world_size"] == 2 and len(hashes) == 2
    ck = load_checkpoint(runs["ddp"] / "checkpoints" / "last.pt")
    assert hashes[0] == hashes[1] == state_hash({n: ck["model"][n] for n in runs["param_names"]})
    assert sorted(p.name for p in (runs["ddp"] / "checkpoints").iterdir()) == ["last.pt"]  # no stray temp files
    assert metrics["reports"] == {}  # --no-eval


def test_resume_with_a_different_number_of_processes(runs, tmp_path):
    out = tmp_path / "resumed"
    ck_path = runs["ddp"] / "checkpoints" / "last.pt"
    assert main(cli_args(runs["synth"], out, "train.steps=4", "train.batch_size=2", extra=["--resume", str(ck_path)])) == 0
    ck = load_checkpoint(out / "checkpoints" / "last.pt")
    assert ck["step"] == 4 and ck["world_size"] == 1
    assert_close_states(ck["model"], runs["at4"])


def test_resume_with_a_different_global_batch_is_refused(runs, tmp_path, capsys):
    ck_path = runs["ddp"] / "checkpoints" / "last.pt"
    rc = main(cli_args(runs["synth"], tmp_path / "bad", "train.steps=4", "train.batch_size=1",
                       extra=["--resume", str(ck_path)]))
    assert rc == 2
    assert "global batch of 2" in capsys.readouterr().err


def test_every_parameter_takes_part_and_freeze_bn_keeps_statistics(runs):
    # find_unused_parameters=False is only right if every trainable parameter (DIFL head included) gets a gradient
    assert runs["grads_present"] and all(runs["grads_present"].values()), \
        [n for n, ok in runs["grads_present"].items() if not ok]
    assert any(n.startswith("domain_head.") for n in runs["grads_present"])
    stats = [k for k in runs["at4"] if k.endswith(("running_mean", "running_var"))]
    assert stats
    for k in stats:
        assert torch.equal(runs["at4"][k], runs["init"][k]), k


# ---- the loss normalisers under a real 2-process gloo group -------------------------------------------------------
def _global_problem():
    g = torch.Generator().manual_seed(3)
    heat_x = torch.randn(2, 3, 8, 8, generator=g)
    heat_t = torch.rand(2, 3, 8, 8, generator=g) * 0.9
    heat_t[0, 0, 1, 1] = heat_t[0, 2, 4, 5] = heat_t[0, 1, 6, 6] = heat_t[1, 1, 2, 3] = 1.0  # 3 peaks vs 1 peak
    box_x = torch.randn(4, 10, generator=g)
    box_t = torch.randn(4, 10, generator=g)
    box_split = (3, 1)  # 3 objects on rank 0, 1 on rank 1
    dep_x = torch.randn(2, 1, 5, 2, 3, generator=g)
    dep_t = torch.randint(0, 5, (2, 1, 2, 3), generator=g)
    dep_t[0, 0, 0, 0] = -1
    dep_t[1] = -1  # rank 1 has no LiDAR target at all (its depth loss returns early, after the all-reduce)
    return heat_x, heat_t, box_x, box_t, box_split, dep_x, dep_t


def _losses(w, heat_x, heat_t, box_x, box_t, dep_x, dep_t):
    heat = gaussian_focal_loss(heat_x * w[0], heat_t)
    box = box_l1_loss(box_x * w[1], box_t, torch.ones_like(box_t), torch.ones(10))
    dep = depth_loss(dep_x * w[2], dep_t)
    return heat, box, dep


def _worker(rank: int, store: str, out: str):
    dist.init_process_group("gloo", init_method=f"file://{store}", rank=rank, world_size=2,
                            timeout=datetime.timedelta(seconds=60))
    heat_x, heat_t, box_x, box_t, split, dep_x, dep_t = _global_problem()
    rows = slice(0, split[0]) if rank == 0 else slice(split[0], None)
    w = torch.ones(3, requires_grad=True)
    losses = _losses(w, heat_x[rank:rank + 1], heat_t[rank:rank + 1], box_x[rows], box_t[rows],
                     dep_x[rank:rank + 1], dep_t[rank:rank + 1])
    grads = torch.stack([torch.autograd.grad(v, w)[0] for v in losses])  # [3 losses, 3 weights]
    dist.all_reduce(grads)  # what DDP does: the mean of the ranks' gradients
    vals = torch.stack([v.detach() for v in losses])
    dist.all_reduce(vals)
    rm = reduce_mean(torch.tensor(float(rank + 1)))  # a collective: every rank calls it
    if rank == 0:
        torch.save({"grads": grads / 2, "vals": vals / 2, "rm": rm}, out)
    dist.destroy_process_group()


def test_reduce_mean_normalisers_make_rank_averaged_gradients_global(tmp_path):
    out = tmp_path / "res.pt"
    mp.spawn(_worker, args=(str(tmp_path / "store"), str(out)), nprocs=2, join=True)
    res = torch.load(out, weights_only=True)
    heat_x, heat_t, box_x, box_t, _, dep_x, dep_t = _global_problem()
    w = torch.ones(3, requires_grad=True)
    ref = _losses(w, heat_x, heat_t, box_x, box_t, dep_x, dep_t)  # one process, the global batch
    ref_grads = torch.stack([torch.autograd.grad(v, w)[0] for v in ref])
    assert float(res["rm"]) == pytest.approx(1.5)  # mean of 1 and 2 over the two ranks
    assert torch.allclose(res["vals"], torch.stack([v.detach() for v in ref]), rtol=1e-5, atol=1e-6)
    assert torch.allclose(res["grads"], ref_grads, rtol=1e-5, atol=1e-6)
    assert ref_grads.diagonal().abs().min() > 1e-3  # every loss depends on its weight


def test_reduce_mean_single_process_is_identity_and_checks_type():
    x = torch.tensor(4.0, requires_grad=True)
    y = reduce_mean(x)
    assert float(y) == 4.0 and not y.requires_grad
    with pytest.raises(TypeError, match="torch.Tensor"):
        reduce_mean(3)
