"""kill -9 in the middle of a job, for the tests that resume one."""
import os
import signal
import subprocess
import time
from pathlib import Path


def kill_9_when(cmd: list[str], path: Path, seconds: float) -> None:
    """Start ``cmd`` in a session of its own and, once ``path`` exists (or the command ended, or
    ``seconds`` passed), SIGKILL its whole process group: no handler runs, as when the machine
    loses power. The caller checks what the job left."""
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)
    deadline = time.time() + seconds
    while not Path(path).exists() and proc.poll() is None and time.time() < deadline:
        time.sleep(0.02)
    try:
        os.killpg(proc.pid, signal.SIGKILL)
    except ProcessLookupError:          # the command had ended, its group with it
        pass
    proc.wait()
