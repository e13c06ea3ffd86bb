"""A small tmpfs for the full-disk tests (root only; the test is skipped with the reason
otherwise)."""
import contextlib
import os
import shutil
import subprocess
from pathlib import Path

import pytest


@contextlib.contextmanager
def tmpfs(path: Path):
    """Yield ``mount(kilobytes)``: a tmpfs of that size at ``path`` (an empty folder), remounted
    at the new size when called again; unmounted when the block ends. A first mount that this
    machine refuses skips the test; a remount that fails is an error."""
    if os.geteuid() != 0 or shutil.which("mount") is None:
        pytest.skip("needs root to mount a small tmpfs")
    mounted = []

    def mount(kilobytes: int) -> Path:
        options = (["-o", f"remount,size={kilobytes}k"] if mounted else
                   ["-t", "tmpfs", "-o", f"size={kilobytes}k", "tmpfs"])
        made = subprocess.run(["mount", *options, str(path)], capture_output=True, text=True)
        if made.returncode != 0:
            if not mounted:
                pytest.skip(f"cannot mount a tmpfs here: {made.stderr.strip()}")
            raise RuntimeError(f"cannot remount {path}: {made.stderr.strip()}")
        mounted.append(kilobytes)
        return path

    try:
        yield mount
    finally:
        if mounted:
            subprocess.run(["umount", "-l", str(path)], capture_output=True)
