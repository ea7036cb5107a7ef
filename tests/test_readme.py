"""The README's "Use" snippets run as written (the inference one, which needs a trained run, in test_train_cli)."""
import re
from pathlib import Path

import torch

README = Path(__file__).resolve().parent.parent / "README.md"


def use_blocks() -> list[str]:
    text = README.read_text()
    section = text[text.index("## Use\n"): text.index("\n## ", text.index("## Use\n") + 1)]
    return re.findall(r"```python\n(.*?)```", section, re.S)


def test_ops_snippet_runs_as_written():
    blocks = use_blocks()
    assert len(blocks) == 2
    scope = {}
    exec(compile(blocks[0], "README.md (Use: ops)", "exec"), scope)
    bev, geom = scope["bev"], scope["geom"]
    assert geom.shape == (1, 6, 112, 16, 44, 3) and bev.shape == (1, 80, 128, 128)
    assert torch.isfinite(bev).all() and (bev != 0).any()  # the six cameras' rays land in the grid
    assert scope["inputs"].shape == (6, 3, 256, 704)
