"""One writer per output: an exclusive ``flock`` for as long as a command writes there
(``recon run``, ``train``, ``predict``, ``synth``, ``adapt``): ``FOLDER/.lock`` for a folder the
command writes into (``FolderLock``), ``PARENT/.NAME.lock`` for an output published by a rename
into place (``output_lock``), so the lock never sits inside what is replaced.

The kernel releases the lock when the process ends, however it ends, so a lock left by a killed
process is never in the way: its file still names the dead pid, and the next command takes it over
and says so (``FolderLock.took_over``). A second live process gets a one-line ReconError naming
the holder's pid. The file is removed when the holder finishes, before the lock is released.
"""

from __future__ import annotations

import fcntl
import os
from pathlib import Path

from recon.errors import ReconError

LOCK_NAME = ".lock"


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


class FolderLock:
    """``with FolderLock(folder, "recon run"):`` holds ``folder/.lock`` (folder must exist).

    took_over: the pid named by a lock file left by a process that is gone, else None.
    """

    def __init__(self, folder: str | os.PathLike, command: str, name: str = LOCK_NAME, target: str | None = None):
        self.folder, self.command = Path(folder), command
        self.path = self.folder / name
        self.target = Path(target) if target else self.folder  # what the messages name
        self.took_over: int | None = None
        self._file = None

    def acquire(self) -> "FolderLock":
        self._created = []  # folders made for the lock, deepest first: removed again if left empty
        p = self.folder
        while not p.exists() and p != p.parent:
            self._created.append(p)
            p = p.parent
        while True:
            try:
                self.folder.mkdir(parents=True, exist_ok=True)
                f = open(self.path, "a+")
            except OSError as e:
                self._remove_created()
                raise ReconError(f"{self.target}: cannot create the lock file {self.path.name} ({e.strerror}); "
                                 "choose a writable --out") from None
            try:
                fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                f.seek(0)
                holder = f.read().split()
                f.close()
                self._remove_created()
                who = f"another {' '.join(holder[1:]) or 'recon'} (pid {holder[0]})" if holder else "another recon"
                raise ReconError(f"{self.target}: {who} is writing there; wait for it to end or "
                                 "choose another --out") from None
            try:
                if os.fstat(f.fileno()).st_ino == os.stat(self.path).st_ino:
                    break  # locked the file that is there, not one a finishing holder just removed
            except FileNotFoundError:
                pass
            f.close()
        f.seek(0)
        previous = f.read().split()
        if previous and previous[0].isdigit() and int(previous[0]) != os.getpid() and not _pid_alive(int(previous[0])):
            self.took_over = int(previous[0])
        f.seek(0)
        f.truncate()
        f.write(f"{os.getpid()} {self.command}\n")
        f.flush()
        self._file = f
        return self

    def notice(self) -> str | None:
        """One line for a lock taken over from a killed process, else None."""
        if self.took_over is None:
            return None
        return f"{self.target}: took over the lock left by a killed process (pid {self.took_over})"

    def release(self) -> None:
        if self._file is not None:
            self.path.unlink(missing_ok=True)  # while still held: no one can lock a file about to vanish
            self._file.close()
            self._file = None
            self._remove_created()

    def _remove_created(self) -> None:
        for d in getattr(self, "_created", []):
            try:
                d.rmdir()
            except OSError:  # not empty: the command's output is there
                break
        self._created = []

    def __enter__(self) -> "FolderLock":
        return self.acquire()

    def __exit__(self, *exc) -> None:
        self.release()


def output_lock(out: str | os.PathLike, command: str) -> FolderLock:
    """The lock of an output ``out`` (file or folder) published by renaming it into place: held in
    ``out``'s parent (created when the lock is taken) as ``.<name>.lock``."""
    out = Path(out)
    return FolderLock(out.parent, command, name=f".{out.name}.lock", target=str(out))
