"""Named crash points, so a crash test kills a server or a client at exactly the same place on every machine.

`MODFL_DROP_KILL=<glob>` makes the process SIGKILL itself at the first point whose name matches (fnmatch). A timer-based
kill races the machine's load: on a busy CI box it lands before or after the step meant, and the test then checks
nothing. Points (docs/filedrop.md, "Rounds"):

    write:<path>                 a file is complete under its temporary name, not yet renamed to <path> (mid-publish)
    wrote:<path>                 <path> is published (renamed and its folder fsynced); the caller has not gone on yet
    accepted:<client>:rNNNN-pK   the server has handed that client's update to the aggregation (mid-aggregation)

Unset (every real deployment) a point costs one dictionary lookup.
"""

from __future__ import annotations

import fnmatch
import os
import signal

ENV = "MODFL_DROP_KILL"


def kill_point(name: str) -> None:
    pattern = os.environ.get(ENV)
    if pattern and fnmatch.fnmatchcase(name, pattern):
        os.kill(os.getpid(), signal.SIGKILL)
