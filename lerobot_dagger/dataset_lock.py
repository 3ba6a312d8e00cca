"""One writer at a time per dataset: an advisory `flock` held by every command and API that writes.

`waiting_lock(path)` is the blocking counterpart for folders several processes make once and then share (a
benchmark's round 0, the fold policies of a shared round 0): the second process waits instead of being refused.

The lock file sits beside the dataset folder (`<parent>/.<name>.lock`), so that a dataset that does not exist yet
can be locked before it is created and the dataset folder itself holds only LeRobot's files. It records the
holder's PID and command line for the refusal message. `flock` locks are released by the kernel when their holder
dies, so a lock left by a killed process is simply taken over (its stale PID is overwritten). Readers take no lock:
they see committed episodes only (the sidecar's atomic replace is the commit point, see `recorder`).

Within one process the lock is re-entrant (the loop holds it for a whole run while each round's recorder takes it
again); `flock` would otherwise refuse a second open file of the same process.
"""

from __future__ import annotations

import fcntl
import json
import os
import sys
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from lerobot_dagger.errors import DaggerError


class DatasetLockedError(DaggerError, RuntimeError):
    """Another process is writing to the dataset (the message names its PID and command)."""


def lock_path(root: str | Path) -> Path:
    """The lock file of the dataset at `root`: `<parent>/.<name>.lock`."""
    root = Path(root).absolute()
    return root.parent / f".{root.name}.lock"


class DatasetLock:
    """An exclusive, non-blocking, re-entrant (per process) writer lock on the dataset at `root`.

    Use as a context manager or `acquire()` / `release()`. `acquire` raises `DatasetLockedError` at once when
    another live process holds the lock; it never waits.
    """

    # Per-process holders by lock file: (open file, depth). Class-level because re-entrancy is per process.
    _held: dict[Path, list] = {}
    _guard = threading.Lock()

    def __init__(self, root: str | Path, command: str | None = None):
        self.root = Path(root)
        self.path = lock_path(root)
        self.command = command or " ".join(Path(sys.argv[0]).name.split() + sys.argv[1:])
        self._acquired = False

    def acquire(self) -> DatasetLock:
        if self._acquired:
            return self
        with self._guard:
            held = self._held.get(self.path)
            if held is not None:
                held[1] += 1
            else:
                self.path.parent.mkdir(parents=True, exist_ok=True)
                f = open(self.path, "a+")  # noqa: SIM115  (kept open while the lock is held)
                try:
                    fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
                except BlockingIOError:
                    holder = _read_holder(f)
                    f.close()
                    raise DatasetLockedError(
                        f"{self.root} is being written by another process "
                        f"(PID {holder.get('pid', '?')}: {holder.get('command', '?')}); one writer at a time — "
                        f"wait for it to finish or stop it (lock file {self.path})"
                    ) from None
                f.seek(0)
                f.truncate()
                f.write(json.dumps({"pid": os.getpid(), "command": self.command}))
                f.flush()
                self._held[self.path] = [f, 1]
        self._acquired = True
        return self

    def release(self) -> None:
        if not self._acquired:
            return
        self._acquired = False
        with self._guard:
            held = self._held[self.path]
            held[1] -= 1
            if held[1] == 0:
                del self._held[self.path]
                # The file stays (unlinking it would race with a process that has opened but not yet locked it).
                fcntl.flock(held[0], fcntl.LOCK_UN)
                held[0].close()

    def __enter__(self) -> DatasetLock:
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()


def locked_by_another_process(root: str | Path) -> bool:
    """Whether a live process other than this one holds the writer lock of `root` (a probe; takes nothing)."""
    path = lock_path(root)
    if path in DatasetLock._held or not path.exists():
        return False
    with open(path, "a+") as f:
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            return True
        fcntl.flock(f, fcntl.LOCK_UN)
        return False


@contextmanager
def waiting_lock(path: str | Path) -> Iterator[None]:
    """Hold an exclusive `flock` on `lock_path(path)` (`.<name>.lock` beside `path`), waiting while another process
    holds it. Not re-entrant: one holder per process and path."""
    lock = lock_path(path)
    lock.parent.mkdir(parents=True, exist_ok=True)
    with open(lock, "a") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        yield


def _read_holder(f) -> dict:
    try:
        f.seek(0)
        return json.loads(f.read() or "{}")
    except (OSError, json.JSONDecodeError):
        return {}
