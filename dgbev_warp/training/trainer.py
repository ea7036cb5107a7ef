"""The training loop: AdamW, warm-up + cosine/step schedule, gradient clipping, bf16 autocast on CUDA, atomic
checkpoints (``last.pt``, the newest ``step-<step>.pt``, ``best.pt``; each with its config), exact resume, TensorBoard
scalars (training and evaluation), DDP through torchrun, and evaluation on source and target domains (metrics,
predictions files and the nuScenes submission JSON)."""
from __future__ import annotations

import json
import math
import os
import shutil
import sys
import time
from pathlib import Path

import numpy as np
import torch
from torch.profiler import record_function

from ..config import ExperimentConfig, save_config, stored_config_defaults, to_dict
from ..config.compat import keys_with
from ..pipeline.batch import BatchBuilder
from ..pipeline.dg_hooks import DGHooks
from ..pipeline.evaluate import Predictions, predict, score
from .checkpoint import (RESUME_MAY_DIFFER, check_training_checkpoint, config_differences, load_checkpoint,
                         load_training_checkpoint,
                         remove_stale_temp_files, rng_state, save_checkpoint, set_rng_state)
from .data_setup import DomainData, build_domain
from .distributed import (DistInfo, barrier, freeze_batchnorm, gather_objects, global_batch_indices,
                          mean_over_ranks, shard, state_hash, wrap_model)


class NonFiniteLossError(RuntimeError):
    pass


def resolve_device(spec: str, info: DistInfo) -> torch.device:
    if spec == "auto":
        spec = "cuda" if torch.cuda.is_available() else "cpu"
    if spec.startswith("cuda"):
        if not torch.cuda.is_available():
            raise ValueError(f"--device {spec} was requested but CUDA is not available on this machine "
                             "(torch.cuda.is_available() is False); use --device cpu")
        if info.enabled:
            return torch.device("cuda", info.local_rank)
        return torch.device(spec)
    if spec != "cpu":
        raise ValueError(f"--device must be auto, cpu, cuda or cuda:N, got {spec!r}")
    return torch.device("cpu")


def lr_lambda(cfg: ExperimentConfig):
    t = cfg.train

    def f(step: int) -> float:
        warm = min(1.0, (step + 1) / max(1, t.warmup_steps))
        if t.schedule == "cosine":
            p = min(1.0, step / max(1, t.steps))
            return warm * (0.5 * (1.0 + math.cos(math.pi * p)) * 0.99 + 0.01)
        decay = sum(step >= m * t.steps for m in t.step_milestones)
        return warm * (0.1 ** decay)

    return f


class Trainer:
    def __init__(self, cfg: ExperimentConfig, out_dir: Path, info: DistInfo | None = None, log=print,
                 progress: bool = True, train_data: DomainData | None = None):
        self.cfg = cfg.validate()
        self.out = Path(out_dir)
        self.info = info or DistInfo()
        self.log = log if self.info.is_main else (lambda *a, **k: None)
        self.progress = progress  # False: no progress bars (synthetic-data rendering; train() takes its own flag)
        self.device = resolve_device(cfg.train.device, self.info)
        torch.manual_seed(cfg.train.seed)
        np.random.seed(cfg.train.seed)
        # the run folder (and its config.json) is written by _open_run_folder: only once a checkpoint to continue
        # from (resume, load_weights) was checked against this config, so a refused command leaves the folder as it was
        self._folder_open = False
        # train_data: given by an evaluation-only caller (python -m dgbev_warp.eval), which needs the training
        # domain's class names and velocity flag but not its images
        self.rigs = cfg.resolve_rigs()  # data.source / data.target, resolved once for the whole run
        self.train_data: DomainData = train_data or build_domain(cfg, self.rigs.train, "train", self.device,
                                                                 self.log, progress)
        self.dg = DGHooks(cfg, self.rigs.train, self.device)
        self.model = self.dg.build_model(self.train_data, cfg).to(self.device)
        if use_channels_last(cfg.train.memory_format, self.device):
            # NHWC convolutions and batch norms (cuDNN's native layout under bf16: an H100 profile of a training step spent
            # ≈ 10 ms a step converting NCHW <-> NHWC and ≈ 16 ms in NCHW bf16 batch-norm backward kernels)
            self.model = self.model.to(memory_format=torch.channels_last)
        if cfg.train.compile != "off":
            compile_dense_modules(self.model, cfg.train.compile)
        self.builder = BatchBuilder(cfg, self.rigs.train, self.device, self.dg)
        # ddp_model = DDP(ForwardWithExtras(model)) under torchrun (K > 1), else ForwardWithExtras(model)
        self.model, self.ddp_model = wrap_model(self.model, self.info, self.device, sync_bn=cfg.train.sync_bn)
        self.global_batch = cfg.train.batch_size * self.info.world_size
        lr = cfg.train.lr * self.global_batch / cfg.train.lr_reference_batch
        params = [p for p in self.model.parameters() if p.requires_grad]
        # fused AdamW on CUDA: one kernel over all parameters instead of a launch per tensor group (same update rule)
        self.optimizer = torch.optim.AdamW(params, lr=lr, weight_decay=cfg.train.weight_decay,
                                           fused=self.device.type == "cuda")
        self.scheduler = torch.optim.lr_scheduler.LambdaLR(self.optimizer, lr_lambda(cfg))
        self.step = 0
        # train.prefetch: the next step's host batch in a background thread, started before the backward
        # (_prefetch_next); off on the CPU by default, where the cores are busy
        self._use_prefetch = cfg.train.prefetch == "on" or (cfg.train.prefetch == "auto" and self.device.type == "cuda")
        self._pending = None  # (step, Future of its host batch)
        self._end = cfg.train.steps  # no prefetch past the last step (train(stop_at=...) lowers it)
        self._pool = None
        self._saved_step: int | None = None  # step of the last checkpoint this process wrote
        self.writer = None
        self.history: list[dict] = []
        self.config_file = "config.json"  # --eval-only into a run folder writes eval_config.json (cli)
        self._val_data: dict[str, DomainData] = {}  # validation sets, built once per run
        self.best: dict | None = None  # {"metric", "value", "step", "domain"} of checkpoints/best.pt

    # ---- checkpoints -------------------------------------------------------------------------------------------
    def _open_run_folder(self) -> None:
        """Rank 0, once: create the run folder, write ``config.json`` and remove the temp files of checkpoint writes
        that died (:func:`remove_stale_temp_files`)."""
        if self._folder_open or not self.info.is_main:
            return
        self.out.mkdir(parents=True, exist_ok=True)
        save_config(self.cfg, self.out / self.config_file)
        remove_stale_temp_files(self.out / "checkpoints")
        self._folder_open = True

    def _check_fits(self, state, path: Path, saved_config) -> None:
        """``state`` (a model state dict) has exactly this model's tensors and shapes, else a ``ValueError`` that
        says which differ (and how the checkpoint's config differs from this run's, when it has one)."""
        mine = self.model.state_dict()
        if not isinstance(state, dict):
            raise ValueError(f"checkpoint {path} holds no model state dict (found a {type(state).__name__})")
        missing = [k for k in mine if k not in state]
        extra = [k for k in state if k not in mine]
        shapes = [f"{k} {list(state[k].shape)} (this model: {list(v.shape)})" for k, v in mine.items()
                  if k in state and isinstance(state[k], torch.Tensor) and state[k].shape != v.shape]
        if not (missing or extra or shapes):
            return
        parts = [f"{len(shapes)} tensors of another shape, e.g. {', '.join(shapes[:3])}" if shapes else "",
                 f"{len(missing)} of this model's tensors missing, e.g. {', '.join(missing[:3])}" if missing else "",
                 f"{len(extra)} tensors this model does not have, e.g. {', '.join(extra[:3])}" if extra else ""]
        msg = f"checkpoint {path} was written by another architecture: " + "; ".join(p for p in parts if p)
        if isinstance(saved_config, dict):
            diffs = [d for d in config_differences(saved_config, to_dict(self.cfg), stored_config_defaults())
                     if d[0].startswith(ARCHITECTURE_KEYS)]
            if diffs:
                msg += ". Its config differs from this run's in " + _format_diffs(diffs)
        raise ValueError(msg + f". {_own_config_hint(path, isinstance(saved_config, dict))}")

    def save(self, name: str = "last.pt") -> Path | None:
        """Write ``checkpoints/<name>`` (rank 0). Besides the training state it holds the config and what
        :mod:`dgbev_warp.infer` needs to rebuild the model without data (``model_meta``: class names, velocity
        head, training dataset) and the best evaluation so far (``best``)."""
        if not self.info.is_main:
            return None
        self._open_run_folder()
        path = self.out / "checkpoints" / name
        save_checkpoint(path, model=self.model.state_dict(), optimizer=self.optimizer.state_dict(),
                        scheduler=self.scheduler.state_dict(), step=self.step, rng=rng_state(),
                        config=to_dict(self.cfg), global_batch=self.global_batch, world_size=self.info.world_size,
                        model_meta=self.model_meta(), best=self.best)
        if name == "last.pt":
            self._saved_step = self.step
        return path

    def model_meta(self) -> dict:
        return {"class_names": list(self.train_data.class_names), "with_velocity": bool(self.model.dims.with_velocity),
                "train_dataset": self.train_data.name}

    def _save_periodic(self) -> None:
        """``last.pt`` and, with ``train.ckpt_keep = k > 0``, ``step-<step>.pt`` (the same file, hard-linked when the
        file system allows), keeping the newest ``k`` of those."""
        last = self.save()
        keep = self.cfg.train.ckpt_keep
        if last is None or keep <= 0:
            return
        step_ck = last.with_name(f"step-{self.step:07d}.pt")
        step_ck.unlink(missing_ok=True)
        try:
            os.link(last, step_ck)
        except OSError:
            shutil.copyfile(last, step_ck)
        for old in sorted(last.parent.glob("step-*.pt"))[:-keep]:
            old.unlink(missing_ok=True)

    def _evaluate_for_best(self) -> None:
        """``train.eval_every``: evaluate the training domain's validation set, log it to TensorBoard and write
        ``checkpoints/best.pt`` when its NDS* is the best so far (ties keep the earlier checkpoint)."""
        rep = self.evaluate(self.train_data.name, save_predictions=False)
        if not self.info.is_main:
            return
        value = rep.get("NDS_star")
        if value is None or not math.isfinite(value):
            return
        if self.best is None or value > self.best["value"]:
            self.best = {"metric": "NDS_star", "value": float(value), "step": self.step,
                         "domain": self.train_data.name}
            self.save("best.pt")
            self.log(f"step {self.step}: best {self.train_data.name} NDS* {value:.4f} -> checkpoints/best.pt")

    def _last_good(self) -> str:
        path = self.out / "checkpoints" / "last.pt"
        if path.exists():
            when = f"written at step {self._saved_step}" if self._saved_step is not None else "from an earlier run"
            return f"the last good checkpoint is {path} ({when})"
        return "no checkpoint was written yet (the first comes at train.ckpt_every steps)"

    def resume(self, path: Path, ck: dict | None = None) -> None:
        """Continue the run of checkpoint ``path`` (``ck``: its content, when already loaded): its config must equal
        this run's except the keys of :data:`~dgbev_warp.training.checkpoint.RESUME_MAY_DIFFER`, its global batch
        must be this run's, and its model must be this model; otherwise a ``ValueError`` says what differs, and the
        run folder is not touched (:func:`check_resume`)."""
        # step, rng, ... checked before anything is written
        ck = load_training_checkpoint(path, map_location=self.device) if ck is None else \
            check_training_checkpoint(ck, path)
        check_resume(ck, self.cfg, self.info.world_size, path, self.out)
        self._check_fits(ck["model"], path, ck.get("config"))
        self.model.load_state_dict(ck["model"])
        self.optimizer.load_state_dict(ck["optimizer"])
        self.scheduler.load_state_dict(ck["scheduler"])
        # the LR of the next step follows THIS run's schedule (train.steps may have been raised to extend the run)
        for group, base, f in zip(self.optimizer.param_groups, self.scheduler.base_lrs, self.scheduler.lr_lambdas):
            group["lr"] = base * f(self.scheduler.last_epoch)
        self.step = int(ck["step"])
        self.best = ck.get("best") if isinstance(ck.get("best"), dict) else None
        set_rng_state(ck["rng"])
        self._open_run_folder()
        self.log(f"resumed from {path} at step {self.step}")

    def load_weights(self, path: Path, ck: dict | None = None) -> None:
        """Model weights only (for ``--eval-only``): a trainer checkpoint or a bare state dict (``ck``: its content,
        when already loaded). Weights of another architecture are a ``ValueError`` naming the tensors (and config
        keys) that differ."""
        ck = load_checkpoint(path, map_location=self.device) if ck is None else ck
        trainer_ck = isinstance(ck, dict) and "model" in ck
        self._check_fits(ck["model"] if trainer_ck else ck, path, ck.get("config") if trainer_ck else None)
        self.model.load_state_dict(ck["model"] if trainer_ck else ck)
        self.step = int(ck.get("step", 0)) if trainer_ck else 0
        self._open_run_folder()

    # ---- training ----------------------------------------------------------------------------------------------
    def _autocast(self):
        if self.device.type == "cuda" and self.cfg.train.amp == "bf16":
            return torch.autocast("cuda", dtype=torch.bfloat16)
        return torch.autocast(self.device.type, enabled=False)

    def train_step(self) -> dict:
        cfg = self.cfg
        with record_function("step/host_batch"):  # (the wait for the prefetched one, or building it here)
            host = self._host_batch_of(self.step)
        with record_function("step/finish_batch"):
            batch = self.builder.finish(host, self.model.stride)
        self.dg.add_label_counts(batch.pseudo_domains)  # the run's pseudo-domain histogram (any method; on the host)
        self.model.train()
        if cfg.model.freeze_bn:
            freeze_batchnorm(self.model)
        with self._autocast(), record_function("step/forward+loss"):
            # the DIFL head runs inside the (DDP) forward, so DDP sees and averages its gradients
            out = self.ddp_model(batch.images, batch.intrinsics, batch.sensor2ego, batch.img_aug, batch.bev_aug,
                                 depth_scale=batch.depth_scale, camera_digest=batch.camera_digest,
                                 extra=lambda m, o: self.dg.extra_losses(m, o, batch, self.step))
            # (the pipeline's depth targets are in range by construction: their range is not read back)
            losses = self.model.loss(out, batch.gt, batch.depth_targets, check_depth_targets=False)
            losses.update(out.pop("extra_losses"))
            total = sum(v for k, v in losses.items() if k.startswith("loss"))
        self.optimizer.zero_grad(set_to_none=True)
        with record_function("step/backward"):
            self._prefetch_next()  # (here: its Python runs beside the backward's C++ nodes, which leave the GIL free)
            total.backward()  # also on a non-finite loss: every rank joins DDP's gradient all-reduce, none waits
        with record_function("step/clip+finite_check"):
            gnorm = torch.nn.utils.clip_grad_norm_(self.model.parameters(), cfg.train.grad_clip)
            # Both checks in one host read, after the backward is queued: a read between forward and backward would
            # make the host wait for the forward on the GPU before it could queue any of the backward. The weights
            # change only at optimizer.step(), below, so a stop here still leaves them as the last good step made them.
            flags = torch.stack([torch.isfinite(total.detach()), torch.isfinite(gnorm)]).double().tolist()
        flags = mean_over_ranks({"loss": flags[0], "grad": flags[1]}, self.info, self.device)  # decided jointly
        if flags["loss"] != 1.0:
            raise NonFiniteLossError(
                f"non-finite loss at step {self.step}: " + ", ".join(f"{k}={float(v.detach()):.4g}" for k, v in losses.items())
                + f". Training stopped before the weights changed; {self._last_good()}")
        if flags["grad"] != 1.0:  # finite loss, non-finite gradient: DDP's all-reduce gives every rank this
            raise NonFiniteLossError(
                f"non-finite gradient norm ({float(gnorm)}) at step {self.step} with a finite loss "
                f"({float(total.detach()):.4g}). Training stopped before the weights changed; {self._last_good()}")
        with record_function("step/optimizer"):
            self.optimizer.step()
            self.scheduler.step()
        self.step += 1
        names = list(losses)  # the logged values in one host read
        with record_function("step/loss_read"):
            values = torch.stack([losses[k].detach().float() for k in names] + [total.detach().float(),
                                                                               gnorm.detach().float()]).tolist()
        rec = dict(zip(names + ["total"], values[:-1]))
        rec = mean_over_ranks(rec, self.info, self.device)  # = the global-batch losses (normalisers are global)
        rec.update(grad_norm=values[-1], lr=self.scheduler.get_last_lr()[0])
        return rec

    def _host_batch(self, step: int):
        """The host part of training step ``step``'s batch (its items, augmentation, DPA): a function of the step
        and the seed only, so it may run ahead in the prefetch thread."""
        cfg = self.cfg
        idx = shard(global_batch_indices(len(self.train_data.dataset), self.global_batch, step, cfg.train.seed),
                    self.info)
        items = [self.train_data.dataset[int(i)] for i in idx]
        first = self.info.rank * len(idx)  # global-batch slot of this rank's first item: augmentation independent of K
        rngs = [np.random.default_rng([cfg.train.seed, step, first + j, 7]) for j in range(len(idx))]
        return self.builder.prepare(items, rngs)

    def _prefetch_next(self) -> None:
        """With ``train.prefetch``: start building the next step's host batch in the background thread. Called just
        before the backward, whose autograd nodes mostly run in C++ without holding the GIL, so the thread's Python
        runs beside them. Beside the batch's device part and the forward (Python on the main thread) it would compete
        for the GIL: a thread that waits for it gets it back only after the switch interval (5 ms), so a step that
        waits for no GPU work there pays for the thread's time instead of hiding it (``docs/benchmarks.md``)."""
        if self._use_prefetch and self.step + 1 < self._end:
            self._pending = (self.step + 1, self._prefetcher().submit(self._host_batch, self.step + 1))

    def _host_batch_of(self, step: int):
        """Step ``step``'s host batch: the prefetched one when it is for this step, else built now."""
        pending, self._pending = self._pending, None
        if pending is not None:
            ready = pending[1].result()  # waits for it; re-raises its error (e.g. a missing camera) here
            if pending[0] == step:
                return ready
        return self._host_batch(step)

    def _prefetcher(self):
        if self._pool is None:
            from concurrent.futures import ThreadPoolExecutor

            self._pool = ThreadPoolExecutor(1, thread_name_prefix="dgbev_warp_prefetch")
        return self._pool

    def train(self, progress: bool = True, stop_at: int | None = None) -> list[dict]:
        """Train to ``train.steps`` (or stop early at step ``stop_at``, e.g. for a time-limited job; ``--resume``
        then continues exactly: the schedule always refers to ``train.steps``)."""
        from tqdm import tqdm

        cfg = self.cfg.train
        end = cfg.steps if stop_at is None else min(cfg.steps, int(stop_at))
        self._end = end
        if self.info.is_main:
            self._open_run_folder()
        if self.info.is_main and self.writer is None:
            from torch.utils.tensorboard import SummaryWriter

            # the log holds this run's steps up to self.step: records a crashed run wrote after its last checkpoint
            # are dropped (they are trained again), and TensorBoard drops its events after self.step likewise
            _truncate_log(self.out / "train_log.jsonl", self.step)
            self.writer = SummaryWriter(str(self.out / "tensorboard"), purge_step=self.step + 1)
        bar = tqdm(total=cfg.steps, initial=self.step, disable=not (progress and self.info.is_main), desc="train",
                   file=sys.stdout, dynamic_ncols=True)
        t0, n0 = time.perf_counter(), self.step
        plain = not progress and self.info.is_main  # --no-progress: a plain line every train.log_every steps
        try:
            while self.step < end:
                rec = self.train_step()
                rec["step"] = self.step
                self.history.append(rec)
                bar.update(1)
                if self.step % cfg.log_every == 0 or self.step == cfg.steps:
                    bar.set_postfix(loss=f"{rec['total']:.3f}", lr=f"{rec['lr']:.2e}")
                    if plain:
                        print(progress_line(self.step, cfg.steps, rec, time.perf_counter() - t0, self.step - n0),
                              flush=True)
                    if self.writer:
                        for k, v in rec.items():
                            if k != "step":
                                self.writer.add_scalar(f"train/{k}", v, self.step)
                    if self.info.is_main:
                        with open(self.out / "train_log.jsonl", "a") as f:
                            f.write(json.dumps(rec) + "\n")
                if self.step % cfg.ckpt_every == 0 or self.step == end:
                    self._save_periodic()
                if cfg.eval_every and (self.step % cfg.eval_every == 0 or self.step == cfg.steps):
                    self._evaluate_for_best()
        finally:
            bar.close()
            if self.writer:
                self.writer.flush()
        elapsed = time.perf_counter() - t0
        # one hash of the parameters per rank: DDP keeps them bit-identical (BN running statistics are per rank on CPU)
        self.replica_hashes = gather_objects(state_hash(dict(self.model.named_parameters())), self.info)
        if len(set(self.replica_hashes)) != 1:
            self.log(f"WARNING: the {self.info.world_size} processes hold different weights: {self.replica_hashes}")
        self.throughput = (self.step - n0) * self.global_batch / max(elapsed, 1e-9)
        self.log(f"trained {self.step - n0} steps in {elapsed:.1f} s "
                 f"({self.throughput:.2f} samples/s on {self.info.world_size} x {self.device})")
        return self.history

    # ---- evaluation --------------------------------------------------------------------------------------------
    def rig_of(self, domain):
        """The run's resolved rig of ``domain``: a :class:`~dgbev_warp.rigs.Rig`, or ``data.source`` /
        ``data.target`` as the config names it."""
        from ..rigs import Rig

        if isinstance(domain, Rig):
            return domain
        for rig in (self.rigs.source, self.rigs.target):
            if domain == rig.spec:
                return rig
        raise ValueError(f"{domain!r} is not a domain of this run (data.source {self.cfg.data.source!r}, data.target "
                         f"{self.cfg.data.target!r})")

    @torch.no_grad()
    def prepare_evaluation(self, domains) -> None:
        """Open the validation split of every domain the run will evaluate, before a step trains: an empty split,
        a root of the wrong format or a synthetic set still to render is met now, not after the training. The
        sets are kept for :meth:`evaluate`."""
        for rig in map(self.rig_of, domains):
            if rig.spec not in self._val_data:
                self._val_data[rig.spec] = build_domain(self.cfg, rig, "val", self.device, self.log, self.progress)

    def evaluate(self, dataset_name: str, save_predictions: bool = True, max_samples: int | None = None,
                 split: str = "val") -> dict:
        """Detection metrics of ``dataset_name``'s validation split (at most ``max_samples`` of it, else
        ``data.max_val_samples``), plus the depth error by distance band (:mod:`dgbev_warp.pipeline.evaluate`: each
        process predicts its share, rank 0 scores them all). ``split="train"``: its training split, unaugmented
        (what the model was fitted to: a diagnostic)."""
        if split not in ("val", "train"):
            raise ValueError(f"split must be 'val' or 'train', got {split!r}")
        rig = self.rig_of(dataset_name)
        if split == "train":  # a diagnostic: the model's own training samples, unaugmented
            data = build_domain(self.cfg, rig, "train", self.device, self.log, self.progress)
        else:
            self.prepare_evaluation([rig])
            data = self._val_data[rig.spec]
        # each domain at its own input geometry (the paper's input size for its aspect ratio), never cropped to the
        # training domain's; each process predicts its share of the samples
        n = len(data.dataset) if max_samples is None else min(len(data.dataset), int(max_samples))
        mine = np.arange(n)[self.info.rank::self.info.world_size]
        part, depth_err, input_hw = predict(self.model, self.dg, self.cfg, data, mine, self.device, self._autocast)
        parts = gather_objects(part, self.info)
        if not self.info.is_main:
            barrier(self.info)
            return {}
        p = Predictions()
        for q in parts:
            p.extend(q)
        report = score(self.model, data, p)
        report["input_size"] = list(input_hw)
        report["depth_abs_rel"] = depth_err.result()  # this process's samples (all of them without DDP)
        if save_predictions:
            from .exports import write_predictions

            write_predictions(self.out, data, p, bool(self.model.dims.with_velocity))
        self._log_eval(rig.spec, report)
        barrier(self.info)
        return report

    def _log_eval(self, dataset_name: str, report: dict) -> None:
        """Scalars ``eval/<dataset>/<metric>`` (mAP, NDS*, the TP errors, NDS where defined) at this step."""
        if self.writer is None:
            from torch.utils.tensorboard import SummaryWriter

            self._open_run_folder()
            self.writer = SummaryWriter(str(self.out / "tensorboard"))
        for key in ("mAP", "NDS_star", "NDS", "mATE", "mASE", "mAOE", "mAVE", "mAAE"):
            v = report.get(key)
            if isinstance(v, (int, float)) and math.isfinite(v):
                self.writer.add_scalar(f"eval/{dataset_name}/{key}", float(v), self.step)
        self.writer.flush()


# config keys (prefixes) that shape the network or its outputs: named when a checkpoint does not fit the model
ARCHITECTURE_KEYS = keys_with("architecture")


# model config keys an evaluation may set differently from the checkpoint's: how the same network runs or trains
EVAL_MAY_DIFFER = keys_with("eval")


def check_resume(ck, cfg: ExperimentConfig, world_size: int, path: Path, out: Path) -> None:
    """``--resume``'s checks of checkpoint content ``ck`` against the run ``cfg`` on ``world_size`` processes, before
    any data or model exists: a training checkpoint (optimizer, scheduler, step, RNG state), with its config (a
    checkpoint without one cannot show that it belongs to this run), equal to ``cfg`` except
    :data:`~dgbev_warp.training.checkpoint.RESUME_MAY_DIFFER`, and the same global batch. A ``ValueError`` says
    what differs; ``out`` is named as left untouched."""
    if not isinstance(ck, dict) or not {"model", "optimizer", "scheduler", "step", "rng"} <= set(ck):
        raise ValueError(f"resume: {path} is not a training checkpoint (it lacks the optimizer, scheduler, step "
                         f"or RNG state); --eval-only evaluates bare weights")
    if not isinstance(ck.get("config"), dict):
        raise ValueError(f"resume: checkpoint {path} holds no config (its 'config' entry is missing), so nothing "
                         f"shows which run it continues; it is not resumed under any config. Evaluate it with "
                         f"--eval-only {path} --cfg CONFIG, or start a new run ({out} was left as it was)")
    g_now = cfg.train.batch_size * world_size
    g = int(ck.get("global_batch", g_now))
    if g != g_now:
        raise ValueError(
            f"resume: checkpoint {path} was trained with a global batch of {g} ({ck.get('world_size', '?')} "
            f"processes); this run has {cfg.train.batch_size} x {world_size} = {g_now}. "
            f"An exact resume needs the same global batch: set train.batch_size so that batch_size x processes = {g}")
    diffs = config_differences(ck["config"], to_dict(cfg), stored_config_defaults())
    if diffs:
        raise ValueError(
            f"resume: checkpoint {path} belongs to a run with another config; it differs from this one in "
            f"{_format_diffs(diffs)}. Only {', '.join(RESUME_MAY_DIFFER)} may differ on resume. "
            f"{_own_config_hint(path)} ({out} was left as it was)")


def check_eval(saved_config, cfg: ExperimentConfig, path: Path) -> None:
    """``--eval-only``'s check, before any data or model exists: the evaluation's network (``model.*`` except
    :data:`EVAL_MAY_DIFFER`, and ``idd.*``: the BEV grid, the depth bins and their range, the widths) is the one the
    checkpoint's config ``saved_config`` trained. A grid or depth range of the same tensor shapes would load and
    give wrong boxes, so it is refused like another architecture: a ``ValueError`` naming the keys. A checkpoint
    without a config (bare weights) is checked by its tensors only."""
    if not isinstance(saved_config, dict):
        return
    diffs = [d for d in config_differences(saved_config, to_dict(cfg), stored_config_defaults(), may_differ=())
             if d[0].startswith(("model.", "idd.")) and d[0] not in EVAL_MAY_DIFFER]
    if diffs:
        raise ValueError(f"checkpoint {path} was trained with another architecture or geometry than this evaluation "
                         f"asks for: its config differs in {_format_diffs(diffs)}. {_own_config_hint(path)}")


def _format_diffs(diffs, limit: int = 8) -> str:
    text = ", ".join(f"{k} (checkpoint {a!r}, this run {b!r})" for k, a, b in diffs[:limit])
    return text + (f" and {len(diffs) - limit} more" if len(diffs) > limit else "")


def _own_config_hint(path: Path, has_config: bool = True) -> str:
    if not has_config:
        return "It holds no config: give --cfg with the config it was trained with"
    own = Path(path).parent.parent / "config.json"
    where = f" (also in --cfg {own})" if own.is_file() else ""
    return (f"Without --cfg and without --set overrides of those keys, the checkpoint's own config{where} is "
            f"used")


def progress_line(step: int, total: int, rec: dict, elapsed: float, done: int) -> str:
    """The ``--no-progress`` line: ``step 40/60 (67%) loss 3.214 lr 1.00e-03 1.52 s/step eta 0:00:30``."""
    per = elapsed / max(done, 1)
    eta = int(round(per * max(total - step, 0)))
    return (f"step {step}/{total} ({100 * step // max(total, 1)}%) loss {rec['total']:.3f} lr {rec['lr']:.2e} "
            f"{per:.2f} s/step eta {eta // 3600}:{eta // 60 % 60:02d}:{eta % 60:02d}")


def _truncate_log(path: Path, step: int) -> None:
    """Keep the records of ``train_log.jsonl`` up to ``step`` (and drop a partly written last line)."""
    if not path.is_file():
        return
    lines = path.read_text().splitlines(keepends=True)
    keep = []
    for line in lines:
        try:
            rec = json.loads(line)
        except ValueError:
            continue
        if line.endswith("\n") and isinstance(rec, dict) and isinstance(rec.get("step"), int) and rec["step"] <= step:
            keep.append(line)
    if keep != lines:
        tmp = path.with_name(f".{path.name}.tmp")
        tmp.write_text("".join(keep))
        tmp.replace(path)


DENSE_MODULES = ("backbone", "neck", "depthnet", "bev_encoder", "head")


def compile_dense_modules(model: torch.nn.Module, backend: str) -> None:
    """``train.compile = backend``: ``torch.compile`` each dense module of the detector in place (``nn.Module.compile``, so the
    state-dict keys and checkpoints stay those of the eager model). The view transform is not compiled: its Warp
    ops and the torch reference ops run eagerly, so both ``model.ops_backend`` values time the same compiled CNNs."""
    for name in DENSE_MODULES:
        sub = getattr(model, name, None)
        if sub is None:
            raise ValueError(f"train.compile: the model has no module {name!r} (expected {DENSE_MODULES})")
        sub.compile(backend=backend)


def use_channels_last(memory_format: str, device: torch.device) -> bool:
    """``train.memory_format``: "auto" is channels_last on CUDA and contiguous elsewhere."""
    if memory_format == "auto":
        return device.type == "cuda"
    return memory_format == "channels_last"

