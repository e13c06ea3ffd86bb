"""Running the chid command-line tools in process: ``run_cli(main, *args)``."""
from typing import NamedTuple

import pytest


class CliResult(NamedTuple):
    returncode: int
    stdout: str
    stderr: str


@pytest.fixture
def run_cli(capsys):
    """Call ``main(argv)`` (e.g. ``chid.cli.info_main``) and return its exit status and output;
    an argparse error's ``SystemExit`` counts as its status."""
    def run(main, *args) -> CliResult:
        capsys.readouterr()
        try:
            status = main([str(a) for a in args])
        except SystemExit as e:
            status = e.code
        out, err = capsys.readouterr()
        return CliResult(status, out, err)
    return run
