"""Run a script of bench/ or experiments/ as its users run it (``python FOLDER/NAME.py``)."""
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def scripts(folder: str) -> list[str]:
    """The file names of the scripts in ``ROOT/folder``, sorted."""
    return sorted(p.name for p in (ROOT / folder).glob("*.py"))


def run_script(folder: str, name: str, *args, timeout: float = 300) -> str:
    """Run ``python FOLDER/NAME ARGS`` from the repository root; its stdout, after asserting
    that it exited 0 (the end of its stderr otherwise)."""
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    done = subprocess.run([sys.executable, str(ROOT / folder / name), *map(str, args)], cwd=ROOT,
                          env=env, capture_output=True, text=True, timeout=timeout)
    assert done.returncode == 0, f"{folder}/{name} exited {done.returncode}:\n{done.stderr[-3000:]}"
    return done.stdout
