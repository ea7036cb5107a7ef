"""A dataset table (or split file) that is not valid JSON is an error naming the file."""
import pytest

from dgbev_warp.data.formats.lyft_writer import write_lyft
from dgbev_warp.data.formats.nuscenes_writer import write_nuscenes
from dgbev_warp.data.formats.toy import toy_rig, toy_samples
from dgbev_warp.data.readers import open_dataset

SPLITS = {"toy-a": "train", "toy-b": "val"}


def _truncate(path):
    text = path.read_text()
    path.write_text(text[: len(text) // 2])


@pytest.mark.parametrize("table", ["sample_data", "scene", "sample_annotation"])
def test_truncated_nuscenes_table_is_named(tmp_path, table):
    rig = toy_rig(("CAM_FRONT",))
    write_nuscenes(tmp_path, toy_samples(rig), SPLITS, rig)
    path = next(tmp_path.glob(f"v1.0-*/{table}.json"))
    _truncate(path)
    with pytest.raises(ValueError, match=f"table file {path}"):
        open_dataset(tmp_path, split="train")


def test_truncated_lyft_table_and_split_file_are_named(tmp_path):
    rig = toy_rig(("CAM_FRONT",))
    write_lyft(tmp_path, toy_samples(rig), SPLITS, rig)
    path = next(tmp_path.glob("*/sample_data.json"))
    text = path.read_text()
    _truncate(path)
    with pytest.raises(ValueError, match=f"table file {path}"):
        open_dataset(tmp_path, split="train")
    path.write_text(text)
    open_dataset(tmp_path, split="train")  # intact again: it loads
    split = tmp_path / "split.json"
    assert split.is_file()
    _truncate(split)
    with pytest.raises(ValueError, match=f"{split}"):
        open_dataset(tmp_path, split="train")
