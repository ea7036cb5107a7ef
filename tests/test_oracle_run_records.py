"""Run records field by field: which config keys a resume may change, and what the checkpoint digest covers.

* Every key of the resolved config (iterated from the dataclasses, not listed here) is changed in turn: a key outside
  ``RESUME_MAY_DIFFER`` must be reported by ``config_differences`` (what ``Trainer.resume`` refuses on), a key inside
  must not; every ``RESUME_MAY_DIFFER`` entry must name a real key.
* A checkpoint holding what the trainer saves (model, optimizer, scheduler, step, RNG states, config, global batch,
  world size) is tampered with one field at a time, each tensor's bytes, dtype (same bytes) and shape (same bytes)
  included: the digest of every tampered content must differ from the stored one, and the first tampering of each
  kind, written back with the original digest, must be refused by ``load_checkpoint``.
"""
import typing

import pytest
import torch

from dgbev_warp.config import ExperimentConfig, get_preset, to_dict
from dgbev_warp.training.checkpoint import (DIGEST_KEY, RESUME_MAY_DIFFER, config_differences, load_checkpoint,
                                            payload_digest, rng_state, save_checkpoint)
from config_leaves import config_leaves


def _other_value(value, typ):
    """A value of type ``typ`` different from ``value``."""
    origin, args = typing.get_origin(typ), typing.get_args(typ)
    if origin in (typing.Union, __import__("types").UnionType):
        inner = [a for a in args if a is not type(None)][0]
        if value is None:
            return _default_of(inner)
        return None
    if typ is bool:
        return not value
    if typ is int:
        return value + 3
    if typ is float:
        return value + 0.125
    if typ is str:
        return value + "-x"
    if origin is typing.Literal:  # a choice: another of the annotation's choices
        return next(a for a in args if a != value)
    if origin is tuple:
        return [_other_value(v, t) for v, t in zip(value, args if args[-1] is not Ellipsis else [args[0]] * len(value))]
    raise AssertionError(f"no rule for {typ}")


def _default_of(typ):
    origin, args = typing.get_origin(typ), typing.get_args(typ)
    if origin is tuple:
        return [1.0, 2.0] if args[-1] is Ellipsis else [_default_of(a) for a in args]
    return {bool: True, int: 7, float: 0.5, str: "x"}[typ]


def _set(d: dict, key: str, value) -> None:
    *path, last = key.split(".")
    for p in path:
        d = d[p]
    d[last] = value


def _get(d: dict, key: str):
    for p in key.split("."):
        d = d[p]
    return d


LEAVES = list(config_leaves(ExperimentConfig))


def test_every_resume_may_differ_entry_is_a_config_key():
    keys = {k for k, _ in LEAVES}
    assert set(RESUME_MAY_DIFFER) <= keys, set(RESUME_MAY_DIFFER) - keys
    assert len(LEAVES) > 60  # the walk found the whole config


@pytest.mark.parametrize("key,typ", LEAVES, ids=[k for k, _ in LEAVES])
def test_each_config_key_is_refused_on_resume_unless_it_may_differ(key, typ):
    saved = to_dict(get_preset("cpu_smoke"))
    requested = to_dict(get_preset("cpu_smoke"))
    _set(requested, key, _other_value(_get(saved, key), typ))
    diffs = config_differences(saved, requested, to_dict(ExperimentConfig()))
    if key in RESUME_MAY_DIFFER:
        assert diffs == []
    else:
        assert [d[0] for d in diffs] == [key]
    # a key the saved config lacks counts as its default: changed from the default, it is still refused
    del_saved = to_dict(get_preset("cpu_smoke"))
    *path, last = key.split(".")
    parent = del_saved
    for p in path:
        parent = parent[p]
    parent.pop(last)
    req = to_dict(ExperimentConfig())
    _set(req, key, _other_value(_get(req, key), typ))
    got = [d[0] for d in config_differences(del_saved, req, to_dict(ExperimentConfig()))]
    assert (key in got) == (key not in RESUME_MAY_DIFFER)


def _content():
    """What ``Trainer.save`` stores, from a small real model, optimizer and scheduler."""
    torch.manual_seed(0)
    model = torch.nn.Sequential(torch.nn.Conv2d(3, 4, 3), torch.nn.BatchNorm2d(4), torch.nn.Linear(2, 2))
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: 1.0)
    model(torch.randn(2, 3, 6, 4)).sum().backward()
    opt.step()
    sched.step()
    return dict(model=model.state_dict(), optimizer=opt.state_dict(), scheduler=sched.state_dict(), step=17,
                rng=rng_state(), config=to_dict(get_preset("cpu_smoke")), global_batch=4, world_size=1)


def _tensor_paths(obj, path=()):
    if isinstance(obj, torch.Tensor):
        yield path
    elif isinstance(obj, dict):
        for k, v in obj.items():
            yield from _tensor_paths(v, path + (k,))
    elif isinstance(obj, (list, tuple)):
        for i, v in enumerate(obj):
            yield from _tensor_paths(v, path + (i,))


def _leaf_paths(obj, path=()):
    """Paths of the non-container leaves that are not tensors (numbers, strings, None): all of them, except that of
    a list only the first and the last element (the Python RNG state is a list of 625 integers)."""
    if isinstance(obj, dict):
        for k, v in obj.items():
            yield from _leaf_paths(v, path + (k,))
    elif isinstance(obj, (list, tuple)):
        for i in sorted({0, len(obj) - 1}) if obj else ():
            yield from _leaf_paths(obj[i], path + (i,))
    elif not isinstance(obj, torch.Tensor):
        yield path


def _replace(obj, path, fn):
    if not path:
        return fn(obj)
    if isinstance(obj, dict):
        return {k: (_replace(v, path[1:], fn) if k == path[0] else v) for k, v in obj.items()}
    items = [(_replace(v, path[1:], fn) if i == path[0] else v) for i, v in enumerate(obj)]
    return type(obj)(items)


def _tampered(tmp_path, name, ck, fn):
    """Write ``fn(content)`` with the digest of the untampered content; return the path."""
    digest = ck[DIGEST_KEY]
    content = fn({k: v for k, v in ck.items() if k != DIGEST_KEY})
    path = tmp_path / f"{name}.pt"
    torch.save({**content, DIGEST_KEY: digest}, path)
    return path


def _other_leaf(v):
    if isinstance(v, bool):
        return not v
    if isinstance(v, (int, float)):
        return v + 1
    if isinstance(v, str):
        return v + "x"
    if v is None:
        return 0
    raise AssertionError(type(v))


def test_every_checkpoint_field_and_each_tensors_bytes_dtype_and_shape_are_covered(tmp_path):
    path = tmp_path / "c.pt"
    save_checkpoint(path, **_content())
    ck = torch.load(path, weights_only=True)
    assert load_checkpoint(path)["step"] == 17  # untampered: loads
    content = {k: v for k, v in ck.items() if k != DIGEST_KEY}
    tensors = list(_tensor_paths(content))
    leaves = list(_leaf_paths(content))
    assert {p[0] for p in tensors} >= {"model", "optimizer", "rng"} and len(tensors) > 15
    assert {p[0] for p in leaves} >= {"step", "config", "global_batch", "world_size", "scheduler", "optimizer"}
    cases = []
    for p in tensors:
        cases.append((f"bytes {p}", lambda c, p=p: _replace(c, p, lambda t: _flip_byte(t))))
        cases.append((f"dtype {p}", lambda c, p=p: _replace(c, p, lambda t: _same_bytes_other_dtype(t))))
        cases.append((f"shape {p}", lambda c, p=p: _replace(c, p, lambda t: t.reshape(_reshaped(c, p)))))
    for p in leaves:
        cases.append((f"value {p}", lambda c, p=p: _replace(c, p, _other_leaf)))
    for k in content:  # each top-level field dropped
        cases.append((f"missing {k}", lambda c, k=k: {kk: v for kk, v in c.items() if kk != k}))
    cases.append(("extra field", lambda c: {**c, "note": "x"}))
    cases.append(("field order", lambda c: dict(reversed(list(c.items())))))
    cases.append(("list as tuple", lambda c: {**c, "rng": {**c["rng"], "python": tuple(c["rng"]["python"])}}))
    assert len(cases) > 100
    kinds = set()
    for i, (what, fn) in enumerate(cases):
        # every case: the digest of the tampered content is not the stored one (what load_checkpoint compares) ...
        assert payload_digest(fn(content)) != ck[DIGEST_KEY], what
        kind = what.split(" ")[0]
        if kind not in kinds:  # ... and the first of each kind through the file: the load refuses it
            kinds.add(kind)
            bad = _tampered(tmp_path, f"t{i}", ck, fn)
            with pytest.raises(ValueError, match="does not match the digest"):
                load_checkpoint(bad)


def _flip_byte(t: torch.Tensor) -> torch.Tensor:
    if t.numel() == 0:
        return torch.zeros(1, dtype=t.dtype)
    b = t.detach().clone().contiguous().reshape(-1).view(torch.uint8)
    b[-1] ^= 1
    return b.view(t.dtype).reshape(t.shape)


def _same_bytes_other_dtype(t: torch.Tensor) -> torch.Tensor:
    other = {torch.float32: torch.int32, torch.int32: torch.float32, torch.int64: torch.float64,
             torch.float64: torch.int64, torch.uint8: torch.int8, torch.int8: torch.uint8,
             torch.bool: torch.uint8}[t.dtype]
    if t.dtype == torch.bool:
        return t.to(torch.uint8)
    return t.contiguous().view(other)


def _reshaped(content, p):
    t = content
    for k in p:
        t = t[k]
    return (1,) if t.dim() == 0 else (1, t.numel()) if t.dim() == 1 else (t.numel(),)
