"""``scripts/gpu.sh tests`` with ``T_JOBS``: the stage the GPU machine runs the CUDA tests with. A mistake here costs
device time, so its per-file report is checked here on the CPU: only the files with a selected test are run, and
each file's outcome (passed, failed, stopped by the limit) comes from pytest's exit status."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

FILES = {
    "test_ok.py": "def test_cuda_one():\n    assert True\n\ndef test_cuda_two():\n    assert True\n",
    "test_bad.py": "def test_cuda_fails():\n    assert 1 == 2\n",
    "test_none.py": "def test_cpu_only():\n    assert True\n",
    "test_slow.py": "import time\n\ndef test_cuda_slow():\n    time.sleep(120)\n",
}


def test_the_tests_stage_reports_each_file_by_its_exit_status(tmp_path):
    suite = tmp_path / "suite"
    suite.mkdir()
    for name, body in FILES.items():
        (suite / name).write_text(body)
    out = tmp_path / "out"
    env = dict(os.environ, OUT=str(out), T_JOBS="2", T_TEST="15",
               PATH=f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}")
    # -q as a user passes it: the stage adds its own, and a doubled -q drops pytest's summary line
    run = subprocess.run(["bash", str(ROOT / "scripts" / "gpu.sh"), "tests", "-q", "-k", "cuda",
                          str(suite)], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr[-2000:]
    report = dict(line.split(": ", 1) for line in (out / "pytest_files.txt").read_text().splitlines())
    assert "files with selected tests: 3 of 4" in run.stdout
    names = {Path(k).name: v for k, v in report.items()}
    assert set(names) == {"test_ok.py", "test_bad.py", "test_slow.py"}  # the file with nothing selected is not run
    assert names["test_ok.py"].startswith("passed") and "2 passed" in names["test_ok.py"]
    assert names["test_bad.py"].startswith("FAILED") and "1 failed" in names["test_bad.py"]
    assert names["test_slow.py"] == "stopped by T_TEST"
    assert "FAILED" in (out / "pytest_cuda.txt").read_text()  # the failing test's line is kept with the outputs
