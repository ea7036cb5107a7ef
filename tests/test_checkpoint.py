import pickle

import numpy as np
import pytest
import torch

from dgbev_warp.training.checkpoint import load_checkpoint, rng_state, save_checkpoint, set_rng_state


def test_round_trip_and_rng_restore(tmp_path):
    torch.manual_seed(5)
    np.random.seed(5)
    state = rng_state()
    a = (torch.rand(3), np.random.rand(2))
    save_checkpoint(tmp_path / "c.pt", model={"w": torch.ones(2)}, step=3, rng=state)
    ck = load_checkpoint(tmp_path / "c.pt")
    set_rng_state(ck["rng"])
    b = (torch.rand(3), np.random.rand(2))
    assert torch.equal(a[0], b[0]) and np.array_equal(a[1], b[1]) and ck["step"] == 3
    assert not list(tmp_path.glob(".*tmp*"))  # written atomically: no temp file left


class _Evil:
    def __reduce__(self):
        return (print, ("this must not run",))


def test_checkpoint_with_code_is_refused(tmp_path):
    p = tmp_path / "evil.pt"
    with open(p, "wb") as f:
        pickle.dump({"x": _Evil()}, f)
    with pytest.raises(ValueError, match="weights_only"):
        load_checkpoint(p)


def test_missing_checkpoint_named():
    with pytest.raises(FileNotFoundError, match="nope.pt"):
        load_checkpoint("nope.pt")


def _content():
    return {"model": {"w": torch.arange(4096, dtype=torch.float32), "bf16": torch.ones(3, dtype=torch.bfloat16),
                      "nhwc": torch.rand(2, 3, 4, 5).to(memory_format=torch.channels_last),
                      "scalar": torch.tensor(7), "empty": torch.zeros(0, 3), "mask": torch.tensor([True, False])},
            "step": 3, "nested": {"t": (1, 2.5, None, "x", True), "l": [float("nan"), -0.0]}, "rng": rng_state()}


def test_digest_survives_the_round_trip_of_every_kind_of_content(tmp_path):
    content = _content()
    save_checkpoint(tmp_path / "c.pt", **content)
    ck = load_checkpoint(tmp_path / "c.pt")  # the digest of the loaded content matches the stored one
    assert "payload_sha256" not in ck and ck["step"] == 3 and ck["nested"]["t"] == (1, 2.5, None, "x", True)
    for k, v in content["model"].items():
        assert torch.equal(ck["model"][k], v), k
    assert torch.load(tmp_path / "c.pt", weights_only=True)["payload_sha256"]  # the digest is stored in the file


def test_overwritten_bytes_are_detected(tmp_path):
    p = tmp_path / "c.pt"
    content = _content()
    save_checkpoint(p, **content)
    data = bytearray(p.read_bytes())
    at = data.find(content["model"]["w"].numpy().tobytes())
    assert at > 0
    data[at + 1000: at + 1008] = b"\xff" * 8  # 8 bytes inside the weights
    p.write_bytes(bytes(data))
    assert torch.load(p, weights_only=True)["step"] == 3  # torch itself loads it without complaint
    with pytest.raises(ValueError, match=r"c\.pt is damaged.*digest"):
        load_checkpoint(p)


def test_checkpoint_without_a_digest_loads_with_a_warning(tmp_path):
    p = tmp_path / "old.pt"
    torch.save({"model": {"w": torch.ones(2)}, "step": 5}, p)
    with pytest.warns(UserWarning, match=r"old\.pt holds no payload digest"):
        ck = load_checkpoint(p)
    assert ck["step"] == 5


def test_empty_checkpoint_says_what_is_wrong(tmp_path):
    p = tmp_path / "empty.pt"
    p.write_bytes(b"")
    with pytest.raises(ValueError, match=r"empty\.pt .*empty \(0 bytes\)"):
        load_checkpoint(p)


def test_truncated_checkpoint_has_a_reason(tmp_path):
    p = tmp_path / "cut.pt"
    save_checkpoint(p, **_content())
    p.write_bytes(p.read_bytes()[:300])
    with pytest.raises(ValueError, match=r"cut\.pt could not be read: .*\(.+\)") as info:
        load_checkpoint(p)
    assert "()" not in str(info.value)


class Thing:  # a class torch.save pickles by reference: weights_only refuses it
    pass


def test_refusal_never_suggests_loading_unsafely(tmp_path):
    p = tmp_path / "obj.pt"
    torch.save({"x": Thing()}, p)
    with pytest.raises(ValueError) as info:
        load_checkpoint(p)
    msg = str(info.value)
    assert "obj.pt" in msg and "weights_only=True" in msg and "Thing" in msg  # names the file, the loader, the class
    for advice in ("weights_only=False", "`weights_only` set to `False`", "safe_globals", "trusted source"):
        assert advice not in msg, advice


def _dead_pid() -> int:
    import subprocess
    import sys

    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


def test_stale_temp_files_of_dead_writers_are_removed(tmp_path):
    import os
    import subprocess
    import sys

    from dgbev_warp.training.checkpoint import remove_stale_temp_files

    dead = tmp_path / f".last.pt.tmp-{_dead_pid()}"
    alive_proc = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        alive = tmp_path / f".last.pt.tmp-{alive_proc.pid}"
        mine = tmp_path / f".last.pt.tmp-{os.getpid()}"
        other = tmp_path / "notes.tmp-1"  # not a checkpoint temp file
        for f in (dead, alive, mine, other):
            f.write_bytes(b"partial")
        assert remove_stale_temp_files(tmp_path) == [dead]
        assert not dead.exists() and alive.exists() and mine.exists() and other.exists()
        dead2 = tmp_path / f".best.pt.tmp-{_dead_pid()}"
        dead2.write_bytes(b"partial")
        save_checkpoint(tmp_path / "last.pt", step=1)  # a write clears the folder of dead writers' files too
        assert not dead2.exists() and alive.exists()
    finally:
        alive_proc.kill()
        alive_proc.wait()


def test_checkpoint_is_fsynced_before_the_rename(tmp_path, monkeypatch):
    # observes the real calls (each goes through to the OS): file fsync, then the rename, then the folder's fsync
    import os

    events = []
    real_fsync, real_replace = os.fsync, os.replace

    def fsync(fd):
        events.append(("fsync", os.readlink(f"/proc/self/fd/{fd}")))
        return real_fsync(fd)

    def replace(src, dst):
        events.append(("replace", str(src), str(dst)))
        return real_replace(src, dst)

    monkeypatch.setattr(os, "fsync", fsync)
    monkeypatch.setattr(os, "replace", replace)
    save_checkpoint(tmp_path / "c.pt", step=1)
    tmp = str(tmp_path / f".c.pt.tmp-{os.getpid()}")
    assert events == [("fsync", tmp), ("replace", tmp, str(tmp_path / "c.pt")), ("fsync", str(tmp_path))]


def test_config_differences_skip_the_keys_a_resume_may_change():
    from dgbev_warp.config import ExperimentConfig, get_preset, to_dict
    from dgbev_warp.training.checkpoint import RESUME_MAY_DIFFER, config_differences

    saved = to_dict(get_preset("cpu_smoke"))
    req = to_dict(get_preset("cpu_smoke"))
    req["train"].update(steps=999, device="cuda", log_every=1, ckpt_every=7, prefetch="on", batch_size=1)
    req["data"]["max_val_samples"] = None
    assert config_differences(saved, req, to_dict(ExperimentConfig())) == []
    req["train"]["lr"] = 0.5
    req["model"]["grid_xbound"] = [-51.2, 51.2, 0.8]
    assert config_differences(saved, req) == [("model.grid_xbound", (-51.2, 51.2, 1.6), (-51.2, 51.2, 0.8)),
                                              ("train.lr", 0.001, 0.5)]
    # a key the saved config lacks counts as its default; lists and tuples compare equal
    req = to_dict(get_preset("cpu_smoke"))
    del saved["model"]["freeze_bn"]
    saved["model"]["grid_ybound"] = list(saved["model"]["grid_ybound"])
    assert config_differences(saved, req, to_dict(ExperimentConfig())) == []
    req["model"]["freeze_bn"] = True
    assert config_differences(saved, req, to_dict(ExperimentConfig())) == [("model.freeze_bn", False, True)]
    assert "train.steps" in RESUME_MAY_DIFFER and "train.lr" not in RESUME_MAY_DIFFER


# ------------------------------------------------------------------------------------------- hostile files, named
def _raw_save(path, content, digest="0" * 64):
    """A file as torch.save writes it, with a (wrong) digest key, so that the loader goes on to check the content."""
    from dgbev_warp.training.checkpoint import DIGEST_KEY

    torch.save({**content, DIGEST_KEY: digest}, path)
    return path


def test_directory_and_fifo_are_not_reported_missing(tmp_path):
    import os

    (tmp_path / "d.pt").mkdir()
    with pytest.raises(ValueError, match=r"d\.pt is a directory, not a checkpoint file"):
        load_checkpoint(tmp_path / "d.pt")
    os.mkfifo(tmp_path / "f.pt")  # opening it to read would block until a writer comes
    with pytest.raises(ValueError, match=r"f\.pt is not a regular file \(a FIFO"):
        load_checkpoint(tmp_path / "f.pt")


def test_sparse_expanded_and_deep_content_is_named(tmp_path):
    import sys

    with pytest.raises(ValueError, match=r"sparse\.pt is damaged: .*sparse_coo tensor"):
        load_checkpoint(_raw_save(tmp_path / "sparse.pt", {"m": torch.eye(3).to_sparse()}))
    # 4 bytes of storage seen as 2**40 floats: digesting it would allocate 4 TiB
    with pytest.raises(ValueError, match=r"expanded\.pt is damaged: .*larger than its storage"):
        load_checkpoint(_raw_save(tmp_path / "expanded.pt", {"m": torch.zeros(1).expand(2**40)}))
    deep = []
    for _ in range(5000):
        deep = [deep]
    limit = sys.getrecursionlimit()
    sys.setrecursionlimit(50_000)
    try:
        _raw_save(tmp_path / "deep.pt", {"m": deep})
    finally:
        sys.setrecursionlimit(limit)
    with pytest.raises(ValueError, match=r"deep\.pt .*nested too deeply"):
        load_checkpoint(tmp_path / "deep.pt")


def _training(**over):
    c = {"model": {"w": torch.ones(2)}, "optimizer": {}, "scheduler": {}, "step": 3, "rng": rng_state()}
    c.update(over)
    return c


@pytest.mark.parametrize("over,match", [
    ({"step": "abc"}, r"has step='abc'; expected an int >= 0"),
    ({"step": -3}, r"has step=-3; expected an int >= 0"),
    ({"step": 2.5}, r"has step=2.5"),
    ({"rng": {"torch": torch.get_rng_state()}}, r"entry 'rng' lacks the entries \['python', 'python_version'"),
    ({"rng": {**rng_state(), "torch": torch.zeros(3)}}, r"entry 'torch' must be a 1-D uint8 tensor"),
    ({"rng": {**rng_state(), "python": [1, 2]}}, r"entry 'python' must be the 625 ints"),
    ({"optimizer": [1]}, r"entry 'optimizer' must be a state dict"),
])
def test_training_checkpoint_entries_are_checked(tmp_path, over, match):
    from dgbev_warp.training.checkpoint import load_training_checkpoint

    save_checkpoint(tmp_path / "last.pt", **_training(**over))
    with pytest.raises(ValueError, match=r"resume: checkpoint .*last\.pt .*" + match):
        load_training_checkpoint(tmp_path / "last.pt")
    save_checkpoint(tmp_path / "good.pt", **_training())
    assert load_training_checkpoint(tmp_path / "good.pt")["step"] == 3


def test_set_rng_state_names_a_missing_entry_before_touching_a_generator():
    state = rng_state()
    del state["numpy"]
    before = torch.get_rng_state()
    with pytest.raises(ValueError, match=r"rng state lacks the entries \['numpy'\]"):
        set_rng_state(state)
    assert torch.equal(torch.get_rng_state(), before)


def test_write_failures_name_the_checkpoint(tmp_path, monkeypatch):
    import errno
    import os

    save_checkpoint(tmp_path / "last.pt", step=1)

    def full(*a, **k):  # what torch's zip writer raises when the disk is full
        raise RuntimeError("[enforce fail at inline_container.cc:783] . PytorchStreamWriter failed writing file "
                           "data/0: file write failed")
    monkeypatch.setattr(torch, "save", full)
    with pytest.raises(OSError, match=r"checkpoint .*last\.pt could not be written \(the write failed: disk full"):
        save_checkpoint(tmp_path / "last.pt", step=2)
    monkeypatch.undo()
    assert load_checkpoint(tmp_path / "last.pt")["step"] == 1 and not list(tmp_path.glob(".*tmp*"))
    if os.geteuid() != 0:  # root writes into read-only folders
        ro = tmp_path / "ro"
        ro.mkdir()
        ro.chmod(0o500)
        try:
            with pytest.raises(OSError, match=r"checkpoint .*ro/last\.pt could not be written") as info:
                save_checkpoint(ro / "last.pt", step=1)
            assert info.value.errno == errno.EACCES
        finally:
            ro.chmod(0o700)


def test_rng_state_restores_from_a_checkpoint_loaded_onto_the_device(device):
    """``load_checkpoint(map_location=device)`` puts the RNG states where the model goes; restoring them must not
    depend on that (torch's generators take CPU tensors only)."""
    import random

    state = rng_state()
    expect = (torch.rand(3), random.random(), np.random.rand())
    moved = {k: (v.to(device) if isinstance(v, torch.Tensor) else v) for k, v in state.items()}
    moved["numpy"] = {**state["numpy"], "keys": state["numpy"]["keys"].to(device)}
    if "cuda" in state:
        moved["cuda"] = [t.to(device) for t in state["cuda"]]
    torch.rand(5), random.random(), np.random.rand()  # the generators move on
    set_rng_state(moved)
    got = (torch.rand(3), random.random(), np.random.rand())
    assert torch.equal(got[0], expect[0]) and got[1:] == expect[1:]
