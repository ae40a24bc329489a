"""Named crash and failure points, and the waiting of a long-running service on a transient I/O error.

`MODFL_DROP_KILL=<glob>` makes the process SIGKILL itself at the first point whose name matches (fnmatch). A timer-based
kill races the machine's load: on a busy CI box it lands before or after the step meant, and the test then checks
nothing. Points (docs/filedrop.md, "Rounds"):

    write:<path>                 a file is complete under its temporary name, not yet renamed to <path> (mid-publish)
    wrote:<path>                 <path> is published (renamed and its folder fsynced); the caller has not gone on yet
    accepted:<client>:rNNNN-pK   the server has handed that client's update to the aggregation (mid-aggregation)

`MODFL_DROP_FAIL=<ERRNO>:<count>:<glob>` makes the first <count> writes whose point `write:<path>` matches fail with that
OS error before anything is written (`fail_point`): a full disk (ENOSPC), a read-only or immutable folder (EROFS,
EPERM) for a moment, the same on every machine, for the retry tests. Unset (every real deployment) a point costs one
dictionary lookup.

`Backoff` is how `modfl drop serve` (without --once) and `modfl drop client --watch` wait out such an error: one line
per retry, waits doubling from 1 s up to 5 minutes, everything already saved kept (every step is idempotent and
resumes from what is on disk).
"""

from __future__ import annotations

import errno
import fnmatch
import os
import signal
import time
from typing import Callable

ENV = "MODFL_DROP_KILL"
FAIL_ENV = "MODFL_DROP_FAIL"

# what a machine does for a while and then stops doing: a full disk or quota, a folder made read-only or immutable (or
# its permissions being fixed), an I/O error of a flaky mount, a busy or stale network file, too many open files
TRANSIENT_ERRNOS = frozenset(getattr(errno, n) for n in (
    "ENOSPC", "EDQUOT", "EROFS", "EACCES", "EPERM", "EIO", "EBUSY", "EAGAIN", "EMFILE", "ENFILE", "ENOMEM", "ESTALE",
    "ETIMEDOUT", "EINTR") if hasattr(errno, n))

_failed: dict[str, int] = {}


def kill_point(name: str) -> None:
    pattern = os.environ.get(ENV)
    if pattern and fnmatch.fnmatchcase(name, pattern):
        os.kill(os.getpid(), signal.SIGKILL)


def fail_point(name: str) -> None:
    """Raise the OS error `MODFL_DROP_FAIL` names, the first <count> times a point matching its glob is reached."""
    spec = os.environ.get(FAIL_ENV)
    if not spec:
        return
    code, count, pattern = spec.split(":", 2)
    if fnmatch.fnmatchcase(name, pattern) and _failed.get(spec, 0) < int(count):
        _failed[spec] = _failed.get(spec, 0) + 1
        num = getattr(errno, code)
        raise OSError(num, os.strerror(num), name.partition(":")[2])


def transient_os_error(e: BaseException) -> OSError | None:
    """The OS error behind `e` (itself, or what it was raised from) when a long-running service should wait it out and
    try again, else None (a bug, or a mistake that waiting does not fix: a path that is a file, a missing folder)."""
    for cause in (e, e.__cause__):
        if isinstance(cause, OSError) and cause.errno in TRANSIENT_ERRNOS:
            return cause
    return None


def describe(e: OSError) -> str:
    where = " -> ".join(str(f) for f in (e.filename, e.filename2) if f is not None)
    what = e.strerror or errno.errorcode.get(e.errno or -1, str(e))
    return f"{where}: {what}" if where else what


class Backoff:
    """Waits between the retries of a long-running service: `first_s`, doubling, at most `cap_s`; one log line per
    retry. A failure long after the last one (more than twice the cap) starts again from `first_s`."""

    def __init__(self, log: Callable[[str], None], first_s: float = 1.0, cap_s: float = 300.0,
                 sleep: Callable[[float], None] = time.sleep, clock: Callable[[], float] = time.monotonic):
        self.log, self.first_s, self.cap_s, self.sleep, self.clock = log, first_s, cap_s, sleep, clock
        self.failures, self.last = 0, None

    def wait(self, e: OSError, doing: str) -> float:
        now = self.clock()
        if self.last is not None and now - self.last > 2 * self.cap_s:
            self.failures = 0
        delay = min(self.cap_s, self.first_s * 2 ** self.failures)
        self.failures += 1
        self.log(f"{doing}: {describe(e)}; retrying in {delay:g} s (retry {self.failures}; nothing saved is lost)")
        self.sleep(delay)
        self.last = self.clock()
        return delay

    def reset(self) -> None:
        self.failures, self.last = 0, None
