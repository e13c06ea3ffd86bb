"""The policy package's commands (``[project.scripts]`` entry points), one module per command:
command ``policy-VERB`` is ``policy.cli.VERB.VERB_main(argv=None) -> int`` (chid.cli's naming
rule; ``policy-eval`` is :func:`policy.cli.evaluate.eval_main`). Each module parses and checks
its arguments, calls the library, and prints; the library modules hold no argparse. This is the
last room of the package: it may import every other, and none imports it.
"""
from __future__ import annotations

import os
from pathlib import Path


def folder_error_line(e: OSError, out: Path) -> str:
    """:func:`chid.files.os_error_line` of a failed write into a results folder ``out``, the file
    named as it would lie in ``out``: the folder is written beside it under a temporary name
    (:func:`chid.files.atomic_dir`), gone once the write failed."""
    from chid.files import os_error_line

    if e.filename is not None:
        e = OSError(e.errno, e.strerror, os.fspath(Path(out) / Path(e.filename).name))
    return os_error_line(e)
