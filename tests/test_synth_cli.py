"""Synthetic-dataset CLI: manifest, reuse, argument mismatch, overwrite, unknown rig; end to end through the readers.

The stream comes from the hand-built toy generator (``generator=``) so these tests do not depend on the renderer;
``test_cli_with_world_generator`` runs the real world generator once it exists.
"""
import json
import shutil
import subprocess
import sys

import pytest

from dgbev_warp.data.formats.toy import toy_rig, toy_samples
from dgbev_warp.data.readers import open_dataset
from dgbev_warp.data.synth.cli import MANIFEST, RENDERED, ensure_synthetic_dataset, main, prefetch
from dgbev_warp.rigs import get_rig

CAMS = {"nuscenes": ("CAM_FRONT", "CAM_BACK"), "lyft": ("CAM_FRONT", "CAM_BACK"), "waymo": ("FRONT", "SIDE_LEFT")}


def toy_generator(calls):
    def gen(rig, scenes, samples_per_scene, scale, seed, device):
        calls.append(rig)
        return toy_samples(toy_rig(CAMS[rig]), scenes=[f"synth-{i}" for i in range(scenes)],
                           samples_per_scene=samples_per_scene, seed=seed)
    return gen


@pytest.mark.parametrize("rig", ["nuscenes", "lyft", "waymo"])
def test_generate_reuse_and_read(rig, tmp_path, capsys):
    calls = []
    out = tmp_path / rig
    args = dict(rig=rig, out=out, scenes=1, val_scenes=1, samples_per_scene=2, scale=0.05, seed=0, device="cpu")
    ensure_synthetic_dataset(**args, generator=toy_generator(calls))
    manifest = json.loads((out / MANIFEST).read_text())
    assert manifest["complete"] and manifest["args"]["rig"] == rig and manifest["args"]["samples_per_scene"] == 2
    assert manifest["splits"] == {"train": ["synth-0"], "val": ["synth-1"]}
    for split in ("train", "val"):
        reader = open_dataset(out, split)
        assert reader.dataset == rig and len(reader) == 2
        assert len(reader[1].cameras) == 2
    # same arguments: reused, generator not called again
    ensure_synthetic_dataset(**args, generator=toy_generator(calls))
    assert calls == [rig] and "reusing" in capsys.readouterr().out
    # different arguments: error, unless overwrite
    with pytest.raises(ValueError, match="--overwrite"):
        ensure_synthetic_dataset(**{**args, "seed": 1}, generator=toy_generator(calls))
    ensure_synthetic_dataset(**{**args, "seed": 1}, overwrite=True, generator=toy_generator(calls))
    assert json.loads((out / MANIFEST).read_text())["args"]["seed"] == 1 and len(calls) == 2


def test_refuses_foreign_dir_and_bad_args(tmp_path):
    (tmp_path / "keep.txt").write_text("not ours")
    with pytest.raises(ValueError, match="not empty"):
        ensure_synthetic_dataset("nuscenes", tmp_path, 1, 1, 1, 0.05, overwrite=True, generator=toy_generator([]))
    assert (tmp_path / "keep.txt").is_file()
    with pytest.raises(ValueError, match="unknown rig"):
        ensure_synthetic_dataset("kitti", tmp_path / "x", 1, 1, 1, 0.05)
    with pytest.raises(ValueError, match="scenes"):
        ensure_synthetic_dataset("nuscenes", tmp_path / "x", 0, 1, 1, 0.05)
    with pytest.raises(ValueError, match="scale"):
        ensure_synthetic_dataset("nuscenes", tmp_path / "x", 1, 1, 1, -1.0)


@pytest.mark.parametrize("rig", ["nuscenes", "lyft", "waymo"])
def test_incomplete_run_is_replaced_without_touching_user_files(rig, tmp_path):
    out = tmp_path / rig
    args = dict(rig=rig, out=out, scenes=1, val_scenes=1, samples_per_scene=1, scale=0.05, progress=False)
    ensure_synthetic_dataset(**args, generator=toy_generator([]))
    # RENDERED lists everything the writer put there: a re-render may delete exactly these entries
    assert {p.name for p in out.iterdir()} <= set(RENDERED[get_rig(rig).format]) | {MANIFEST}
    manifest = json.loads((out / MANIFEST).read_text())
    (out / MANIFEST).write_text(json.dumps({**manifest, "complete": False}))  # as if the earlier run was killed
    (out / "my_notes.txt").write_text("the user's own file")
    (out / "my_results").mkdir()
    (out / "my_results" / "table.csv").write_text("1,2")
    with pytest.raises(ValueError, match=r"entries the renderer does not write \(my_notes.txt, my_results\); "
                                         "refusing to delete anything"):
        ensure_synthetic_dataset(**args, generator=toy_generator([]))
    assert (out / "my_notes.txt").read_text() == "the user's own file" and (out / "my_results" / "table.csv").is_file()
    assert (out / MANIFEST).is_file()  # nothing was deleted
    (out / "my_notes.txt").unlink()
    shutil.rmtree(out / "my_results")
    calls = []
    ensure_synthetic_dataset(**args, generator=toy_generator(calls))  # only ours left: rendered again
    assert calls == [rig] and json.loads((out / MANIFEST).read_text())["complete"] is True


def test_overwrite_keeps_user_files(tmp_path):
    out = tmp_path / "nus"
    args = dict(rig="nuscenes", out=out, scenes=1, val_scenes=1, samples_per_scene=1, scale=0.05, progress=False)
    ensure_synthetic_dataset(**args, generator=toy_generator([]))
    (out / "keep.txt").write_text("mine")
    with pytest.raises(ValueError, match=r"\(keep.txt\); refusing to delete anything"):
        ensure_synthetic_dataset(**{**args, "seed": 1}, overwrite=True, generator=toy_generator([]))
    assert (out / "keep.txt").is_file() and (out / "samples").is_dir()


@pytest.mark.parametrize("content,match", [
    ("[1, 2]", "must hold a JSON object .* got a list"),
    ('{"args": ', "is not a valid JSON manifest"),
    (b"\xff\xfe", "is not a valid JSON manifest"),
    ('{"args": {"format": "kitti"}, "complete": false}', "names no known dataset format"),
])
def test_bad_manifest_is_named(tmp_path, content, match):
    out = tmp_path / "d"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    m = out / MANIFEST
    m.write_bytes(content) if isinstance(content, bytes) else m.write_text(content)
    with pytest.raises(ValueError, match=match) as info:
        ensure_synthetic_dataset("nuscenes", out, 1, 1, 1, 0.05, generator=toy_generator([]), progress=False)
    assert str(m) in str(info.value) and (out / "keep.txt").is_file()


def test_out_that_is_a_file(tmp_path):
    f = tmp_path / "a_file"
    f.write_text("mine")
    for out in (f, f / "sub"):
        with pytest.raises(SystemExit, match=f"error: --out {out}.* is a file|error: --out {out} is not a directory"):
            main(["--rig", "nuscenes", "--out", str(out), "--scenes", "1", "--samples-per-scene", "1"])
    assert f.read_text() == "mine"


def test_cli_unknown_rig_exits_with_message(tmp_path):
    r = subprocess.run([sys.executable, "-m", "dgbev_warp.data.synth", "--rig", "kitti", "--out", str(tmp_path),
                        "--scenes", "1", "--val-scenes", "1", "--samples-per-scene", "1"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode != 0 and "kitti" in r.stderr


def test_cli_with_world_generator(tmp_path):
    pytest.importorskip("dgbev_warp.data.synth.generate", reason="world generator not landed yet")
    out = tmp_path / "nus"
    # the command line as written: no --val-scenes (default ceil(scenes / 8) = 1)
    r = subprocess.run([sys.executable, "-m", "dgbev_warp.data.synth", "--rig", "nuscenes", "--out", str(out),
                        "--scenes", "1", "--samples-per-scene", "2", "--scale", "0.05"],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    reader = open_dataset(out, "val")
    assert len(reader) == 2 and len(reader[0].cameras) == 6
    assert reader[0].cameras[0].load_image().shape[2] == 3


def test_prefetch_keeps_order_and_reraises():
    assert list(prefetch(iter(range(50)), depth=3)) == list(range(50))

    def failing():
        yield 1
        yield 2
        raise RuntimeError("render failed at sample 3")

    got = []
    with pytest.raises(RuntimeError, match="sample 3"):
        for x in prefetch(failing(), depth=1):
            got.append(x)
    assert got == [1, 2]


def test_prefetch_stops_the_producer_when_the_consumer_stops():
    produced = []

    def endless():
        i = 0
        while True:
            produced.append(i)
            yield i
            i += 1

    it = prefetch(endless(), depth=2)
    assert [next(it) for _ in range(3)] == [0, 1, 2]
    it.close()  # the consumer stops (as on an exception in the writer): the producer must stop, not run forever
    n = len(produced)
    import time

    time.sleep(0.3)
    assert len(produced) == n <= 3 + 2 + 2


def test_progress_false_prints_no_bar(tmp_path, capfd):
    ensure_synthetic_dataset("nuscenes", tmp_path / "quiet", 1, 1, 2, 0.05, generator=toy_generator([]),
                             progress=False)
    quiet = capfd.readouterr()
    ensure_synthetic_dataset("nuscenes", tmp_path / "loud", 1, 1, 2, 0.05, generator=toy_generator([]))
    loud = capfd.readouterr()
    assert "nuscenes synth" in loud.err  # the bar is on by default
    assert "synth" not in quiet.err + quiet.out and "sample/s" not in quiet.err + quiet.out
