"""What a killed process leaves behind, and how the next one copes with it.

Two tools for writers that may be killed (SIGKILL, pre-emption) at any moment:

- :class:`FileLock`: an exclusive ``flock`` on a lock file. The kernel
  releases it when the holding process dies, however it dies, so a restarted
  run waits for the previous one to be gone before it touches what that one
  was writing. The file holds the holder's pid, only to name it in errors.
  Locks are advisory and per host: they protect one folder against two
  processes of the same machine (a requeued job started while the killed one
  is still exiting, two runs started on one workdir), not across hosts of a
  network file system.
- :func:`remove_tree`: removes an unfinished folder, tolerating entries that
  vanish or appear while it runs.
- :func:`write_text_atomic`: a small file replaced in one step, so a kill
  leaves either the old file or the new one, never half of one.
"""

from __future__ import annotations

import errno
import fcntl
import os
import pathlib
import shutil
import time

from lccnet_jax.errors import LccnetError

PathLike = str | os.PathLike


class LockTimeoutError(LccnetError, RuntimeError):
    """Another live process holds the lock."""


class FileLock:
    """An exclusive lock on ``path`` (created if missing), held until :meth:`release`.

    Args:
      path: the lock file.
      timeout_s: seconds to wait for another holder to release it; ``None``
        waits as long as it takes.
      purpose: what the lock protects, for messages (e.g. ``"training workdir
        /runs/a"``).
      on_wait: called once with a message when the lock is busy (e.g. a log
        function); None: silent.

    Raises:
      LockTimeoutError: still held by another process after ``timeout_s``.
    """

    def __init__(self, path: PathLike, *, timeout_s: float | None, purpose: str, on_wait=None):
        self.path = pathlib.Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        deadline = None if timeout_s is None else time.monotonic() + float(timeout_s)
        waited = False
        try:
            while True:
                try:
                    fcntl.flock(self._fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                    break
                except BlockingIOError:
                    holder = self._holder()
                    if holder == f"pid {os.getpid()}":
                        raise LockTimeoutError(
                            f"{purpose} is already in use in this process (lock file {self.path}); "
                            "close the other user first"
                        ) from None
                    if deadline is not None and time.monotonic() > deadline:
                        raise LockTimeoutError(
                            f"{purpose} is in use by another process ({holder}; lock file {self.path}); "
                            f"waited {timeout_s:.0f} s. Stop that process or use another folder."
                        ) from None
                    if not waited and on_wait is not None:
                        on_wait(f"waiting for {purpose}: in use by another process ({holder}; lock file {self.path})")
                    waited = True
                    time.sleep(0.2)
            os.ftruncate(self._fd, 0)
            os.write(self._fd, f"{os.getpid()}\n".encode())
        except BaseException:
            os.close(self._fd)
            self._fd = None
            raise

    def _holder(self) -> str:
        try:
            pid = self.path.read_text().strip()
        except OSError:
            pid = ""
        return f"pid {pid}" if pid else "pid unknown"

    @property
    def held(self) -> bool:
        return self._fd is not None

    def release(self) -> None:
        """Releases the lock (the file stays; an idle lock file is harmless)."""
        if self._fd is not None:
            fcntl.flock(self._fd, fcntl.LOCK_UN)
            os.close(self._fd)
            self._fd = None

    def __del__(self) -> None:  # an owner dropped after an error must not keep the folder locked
        try:
            self.release()
        except Exception:  # interpreter shutdown: the kernel releases it at exit anyway
            pass

    def __enter__(self) -> FileLock:
        return self

    def __exit__(self, *exc) -> None:
        self.release()


def remove_tree(path: PathLike, *, attempts: int = 5) -> None:
    """Removes the folder ``path`` if it exists.

    ``shutil.rmtree`` fails when an entry disappears (``FileNotFoundError``)
    or appears (``ENOTEMPTY``) while it walks the tree; both are retried, a
    missing ``path`` is not an error.

    Raises:
      OSError: ``path`` still could not be removed after ``attempts`` tries
        (the message names it).
    """
    path = pathlib.Path(path)
    for attempt in range(attempts):
        try:
            if path.is_symlink() or path.is_file():
                path.unlink()
            else:
                shutil.rmtree(path)
            return
        except FileNotFoundError:
            if not os.path.lexists(path):
                return
        except OSError as err:
            if err.errno not in (errno.ENOTEMPTY, errno.EEXIST) or attempt == attempts - 1:
                raise OSError(err.errno, f"could not remove the unfinished folder {path}: {err.strerror}") from err
        time.sleep(0.05 * (attempt + 1))
    if os.path.lexists(path):
        raise OSError(errno.ENOTEMPTY, f"could not remove the unfinished folder {path}: entries keep appearing")


def write_text_atomic(path: PathLike, text: str) -> pathlib.Path:
    """Writes ``text`` (UTF-8) to ``path`` through a temporary file beside it renamed over it; returns ``path``.

    The parent folder is created. A process killed while writing leaves the
    previous file (and at most a ``<name>.tmp.<pid>`` beside it), never a partial one.
    """
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f"{path.name}.tmp.{os.getpid()}")
    with open(tmp, "w", encoding="utf-8") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    return path
