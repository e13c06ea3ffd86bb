"""bench/gpu_check.sh runs its CPU dry run end to end: every stage's command and its report.

The GPU run itself needs a GPU; the dry run is the same script with tiny sizes on the CPU
(CUDA_VISIBLE_DEVICES=""), so that a broken option or a renamed column fails here first. Its
numbers are not asserted.
"""
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
SCRIPT = ROOT / "bench" / "gpu_check.sh"


def _run(*args, timeout=900):
    # the entry points (chid-generate, prnet-train, torchrun, policy-train) beside this Python
    env = {**os.environ, "PYTHONPATH": str(ROOT), "PYTHON": sys.executable,
           "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ.get('PATH', '')}"}
    return subprocess.run(["bash", str(SCRIPT), *map(str, args)], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=timeout)


def test_an_unknown_argument_is_one_line_and_exit_2():
    done = _run("--gpu")
    assert done.returncode == 2
    assert done.stderr.strip() == "gpu_check.sh: unknown argument --gpu (--dry-run, --out DIR)"


@pytest.mark.slow
def test_the_dry_run_runs_every_stage_and_reports_it(tmp_path):
    done = _run("--dry-run", "--out", tmp_path / "check")
    assert done.returncode == 0, done.stderr[-3000:]
    out = done.stdout
    assert "device cpu" in out and "(dry run)" in out
    assert "data: 40 training pairs" in out
    assert "loader: num_workers=0, per pair:" in out and "loader: threads=1, threads:" in out
    for stage in ("prnet-train:", "torchrun:"):
        line = next(x for x in out.splitlines() if x.startswith(stage))
        assert "steps/s" in line and "batch 4" in line and "peak GPU memory n/a" in line
    assert "policy-train --preset cpu: 2 of 2 push steps logged" in out
    assert "gpu_check: done in" in out
    for run in ("prnet", "prnet-torchrun"):
        assert (tmp_path / "check" / run / "last.pt").is_file()
