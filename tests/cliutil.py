"""Running `modfl ARGS` through the real entry point inside the test process."""

from __future__ import annotations

import sys
from pathlib import Path

from modfl import cli


def main(capsys, *args: str) -> tuple[int, str, str]:
    """(exit status, stdout, stderr) of `modfl ARGS`; afterwards the command's run-directory locks are released, as
    its process's exit would release them."""
    from modfl.core import locks
    cli._run_dir = None
    old = sys.argv
    sys.argv = ["modfl", *args]
    try:
        cli.main()
        code = 0
    except SystemExit as e:
        code = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
    finally:
        sys.argv = old
        for d in list(locks._HELD):
            locks.unlock_dir(Path(d))
    o, e = capsys.readouterr()
    return code, o, e
