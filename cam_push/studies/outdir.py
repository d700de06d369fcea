"""The output folder of a run: checked before any computation, locked while a run writes it,
and left resumable when the run is interrupted.

* ``prepare(out)`` creates ``out`` (with its parents) and writes a probe file into it, so an
  ``--out`` that cannot be created or written (``/proc/x``, a read-only disk) is a one-line
  error before anything is computed. What it created is removed again on that error.
* ``OutputLock``: ``out/.cam-push.lock``, created atomically (``O_CREAT | O_EXCL``), holds the
  run's pid, host, command and start time. A second run into the same folder finds it and
  stops at once with a one-line error (``OutDirError``) naming the other run. A lock whose pid
  no longer runs on this host (the run was killed with ``kill -9``, or its machine rebooted)
  is stale: the next run says so, removes it and takes the folder. A lock from another host
  cannot be checked: the message says to remove the file once that run is gone. The lock is
  released when the run ends, whatever the reason.
* ``signals_raise()``: while it is active, SIGTERM raises ``Interrupted`` in the main thread,
  as SIGINT (Ctrl-C) does, so a run that is stopped unwinds like one that fails (a signal that
  lands in code whose exceptions Python ignores, such as a garbage-collector callback, is
  raised again at the run's next safe point, ``check_interrupted``): the commands
  record ``status: interrupted``, release the lock and exit with 128 + the signal number (130,
  143) after one line, without a traceback. JAX runs a compiled call without returning to
  Python, so the signal takes effect when the running call (a sweep chunk, a search round)
  returns.
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import signal
import socket
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from pathlib import Path

__all__ = [
    "LOCK_NAME",
    "Interrupted",
    "OutDirError",
    "OutputLock",
    "check_interrupted",
    "clear_interrupted",
    "first_missing",
    "interruption",
    "prepare",
    "remove_created",
    "signals_raise",
]

LOCK_NAME = ".cam-push.lock"
# Locks this process holds, by lock path, with their nesting depth: the command line locks the
# folder, and the library call it makes (``sweep.run_sweep``) locks it again.
_HELD: dict[str, int] = {}
# A lock file that is still empty after this long was left by a run killed between creating
# and writing it (microseconds apart): stale.
_EMPTY_LOCK_STALE_S = 10.0


class OutDirError(Exception):
    """A user-facing problem with an output folder; ``str(e)`` is one line."""


class Interrupted(KeyboardInterrupt):
    """The run was stopped by a signal (SIGINT or SIGTERM); ``exit_code`` is 128 + signum."""

    def __init__(self, signum: int):
        self.signum = signum
        self.exit_code = 128 + signum
        super().__init__(signal.Signals(signum).name)

    @property
    def name(self) -> str:
        return signal.Signals(self.signum).name


def first_missing(path: Path) -> Path | None:
    """The outermost ancestor of ``path`` (``path`` included) that does not exist."""
    missing = None
    for p in (path, *path.parents):
        if p.exists():
            break
        missing = p
    return missing


def _reason(e: OSError) -> str:
    return e.strerror or errno.errorcode.get(e.errno or 0, str(e))


def prepare(out: str | os.PathLike) -> Path:
    """Create ``out`` if needed and check that files can be written into it.

    Returns the folder. Raises ``OutDirError`` (one line), having removed what it created.
    """
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise OutDirError(f"--out: {out} exists and is not a directory")
    top = first_missing(out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        remove_created(out, top)
        raise OutDirError(f"--out: cannot create {out} ({_reason(e)})") from None
    try:
        fd, probe = tempfile.mkstemp(dir=out, prefix=".cam-push-probe.")
        os.close(fd)
        os.unlink(probe)
    except OSError as e:
        remove_created(out, top)
        raise OutDirError(f"--out: cannot write into {out} ({_reason(e)})") from None
    return out


def remove_created(out: Path, top: Path | None) -> None:
    """Remove the empty folders from ``out`` up to ``top`` (``first_missing(out)`` before they
    were created); a folder that holds anything stays."""
    if top is None:
        return
    for p in (out, *out.parents):
        with contextlib.suppress(OSError):
            p.rmdir()
        if p == top:
            break


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True  # another user's process
    return True


class OutputLock:
    """``out/.cam-push.lock`` held by this process (see the module docstring).

    Use as a context manager or with ``acquire()`` / ``release()``. ``log`` receives one line
    when a stale lock is taken over.
    """

    def __init__(self, out: str | os.PathLike, command: str = "", log=None):
        self.out = Path(out)
        self.path = self.out / LOCK_NAME
        self.command = command
        self.log = log
        self.held = False
        self.stale: dict | None = None  # the stale lock this one replaced, if any

    def _info(self) -> dict:
        return {
            "pid": os.getpid(),
            "host": socket.gethostname(),
            "command": self.command,
            "started": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        }

    def _create(self) -> bool:
        try:
            fd = os.open(self.path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            return False
        try:
            os.write(fd, (json.dumps(self._info()) + "\n").encode())
        finally:
            os.close(fd)
        return True

    def _read(self) -> dict | None:
        """The lock's content; {} for an empty or garbled file, None if it vanished."""
        try:
            text = self.path.read_text()
        except FileNotFoundError:
            return None
        except OSError:
            return {}
        try:
            info = json.loads(text)
        except json.JSONDecodeError:
            return {}
        return info if isinstance(info, dict) else {}

    def _is_stale(self, info: dict) -> bool:
        if not info:
            try:
                age = time.time() - self.path.stat().st_mtime
            except FileNotFoundError:
                return True
            return age > _EMPTY_LOCK_STALE_S
        if info.get("host") != socket.gethostname():
            return False  # cannot tell: another machine's process
        pid = info.get("pid")
        return isinstance(pid, int) and pid != os.getpid() and not _pid_alive(pid)

    def acquire(self) -> OutputLock:
        """Take the lock, or raise ``OutDirError`` naming the run that holds it. A process
        that holds it already takes it again (nested: released by the outermost holder)."""
        key = str(self.path.resolve())
        if key in _HELD:
            _HELD[key] += 1
            self.held = True
            return self
        for _ in range(3):
            if self._create():
                _HELD[key] = 1
                self.held = True
                return self
            info = self._read()
            if info is None:
                continue  # released between our attempt and the read: try again
            if not self._is_stale(info):
                raise OutDirError(self._busy_message(info))
            if self._take_over(info):
                self.stale = info
                if self.log is not None:
                    who = f"pid {info.get('pid', '?')}" if info else "an unknown run"
                    self.log(f"{self.out}: the run that locked it ({who}) is gone; taking over")
        raise OutDirError(f"--out: {self.out} is being locked and unlocked by other runs")

    def _take_over(self, info: dict) -> bool:
        """Remove the stale lock ``info``: moved aside first and checked, so a lock that
        another run created in the meantime is put back instead of deleted."""
        aside = self.path.with_name(f"{LOCK_NAME}.stale.{os.getpid()}")
        try:
            os.rename(self.path, aside)
        except FileNotFoundError:
            return False  # another run took it over first: try again
        try:
            moved = json.loads(aside.read_text() or "{}")
        except (OSError, json.JSONDecodeError):
            moved = {}
        if moved != info:
            with contextlib.suppress(FileExistsError):
                os.link(aside, self.path)  # not the stale one: put it back
        aside.unlink()
        return moved == info

    def _busy_message(self, info: dict) -> str:
        pid, host = info.get("pid", "?"), info.get("host", "?")
        since = f" since {info['started']}" if info.get("started") else ""
        what = f"cam-push {info['command']}" if info.get("command") else "cam-push"
        if host != socket.gethostname():
            return (
                f"--out: {self.out} is in use by {what} (pid {pid} on {host}{since}); wait for "
                f"it to end, use another --out, or delete {self.path} if that run is gone"
            )
        return (
            f"--out: {self.out} is in use by {what} (pid {pid}{since}); wait for it to end "
            "or use another --out"
        )

    def release(self) -> None:
        """Remove the lock file if this process holds it."""
        if not self.held:
            return
        self.held = False
        key = str(self.path.resolve())
        _HELD[key] = _HELD.get(key, 1) - 1
        if _HELD[key] > 0:
            return
        del _HELD[key]
        info = self._read()
        if info is not None and info.get("pid") == os.getpid():
            with contextlib.suppress(FileNotFoundError):
                self.path.unlink()

    def __enter__(self) -> OutputLock:
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()


# The signal number that ``signals_raise``'s handler has raised and no command has handled
# yet (0: none). Python loses an exception raised in some places (a garbage-collector
# callback, which JAX registers) and a C extension may wrap it in its own error (a module's
# initialization); the run then checks this at its next safe point (``check_interrupted``).
_pending = [0]


def check_interrupted() -> None:
    """Raise ``Interrupted`` if a signal arrived whose exception was lost on the way (call at
    points where a run can stop: between sweep chunks, tuning iterations, search rounds)."""
    if _pending[0]:
        raise Interrupted(_pending[0])


def interruption(exc: BaseException) -> Interrupted | None:
    """The ``Interrupted`` behind ``exc``: itself, one in its cause or context chain (an error
    that a signal's exception turned into), or the pending signal; None if it is no interrupt."""
    seen = set()
    e: BaseException | None = exc
    while e is not None and id(e) not in seen:
        if isinstance(e, Interrupted):
            return e
        seen.add(id(e))
        e = e.__cause__ or e.__context__
    if isinstance(exc, KeyboardInterrupt):
        return Interrupted(signal.SIGINT)
    return Interrupted(_pending[0]) if _pending[0] else None


def clear_interrupted() -> None:
    """Forget the pending signal (it has been handled)."""
    _pending[0] = 0


@contextlib.contextmanager
def signals_raise() -> Iterator[None]:
    """SIGINT and SIGTERM raise ``Interrupted`` in the main thread while active (elsewhere a
    no-op: Python delivers signals to the main thread only); the previous handlers return
    after. An ``Interrupted`` that Python would print as "Exception ignored" is dropped
    silently instead: ``check_interrupted`` raises it again."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum, frame):
        _pending[0] = signum
        raise Interrupted(signum)

    old_hook = sys.unraisablehook

    def unraisable(u):
        if not isinstance(u.exc_value, Interrupted):
            old_hook(u)

    old = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    for s in old:
        signal.signal(s, handler)
    sys.unraisablehook = unraisable
    try:
        yield
    finally:
        sys.unraisablehook = old_hook
        for s, h in old.items():
            signal.signal(s, h)
        clear_interrupted()
