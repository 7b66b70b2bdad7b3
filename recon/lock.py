"""One writer per output, and one rule for what a command may replace.

**Lock.** An exclusive ``flock`` for as long as a command writes there
(``recon run``, ``train``, ``predict``, ``synth``, ``adapt``): ``FOLDER/.lock`` for a folder the
command writes into (``FolderLock``), ``PARENT/.NAME.lock`` for an output published by a rename
into place (``output_lock``), so the lock never sits inside what is replaced.

The kernel releases the lock when the process ends, however it ends, so a lock left by a killed
process is never in the way: its file still names the dead pid, and the next command takes it over
and says so (``FolderLock.took_over``). A second live process gets a one-line ReconError naming
the holder's pid. The file is removed when the holder finishes, before the lock is released.

**Overwrite policy** (``claim_output``; every command that writes a folder calls it, and states
it in its ``--help`` with ``OVERWRITE_HELP``): a missing or empty folder is written; a folder
that holds only the same command's earlier output (named, with its entries, by the folder's
``.recon-output`` marker) is replaced; anything else (another command's output, files recon did
not write) is refused with a one-line ReconError unless ``--overwrite``, which replaces all of it
and says what it replaced (``OutputClaim.notice``). ``OutputClaim.mark`` writes the marker.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
import shutil
from dataclasses import dataclass
from pathlib import Path

from recon.cliargs import option
from recon.errors import ReconError
from recon.io import is_atomic_temp, write_failure, write_json_atomic, writing

LOCK_NAME = ".lock"
MARKER = ".recon-output"  # {"command": "recon run", "entries": [top-level names it wrote]}
# recon's own transient entries inside an output folder (locks, staging folders, atomic temporaries)
TRANSIENT_PREFIXES = (".recon-", ".predict.", ".depth-old-")
OVERWRITE_HELP = (
    "replace an --out folder that holds anything but this command's earlier output. Without it: a new or empty "
    "folder is written, one holding only this command's earlier output (listed in its .recon-output file) is "
    "replaced, and any other folder (another command's output, files recon did not write) is refused, untouched "
    "(recon train: an earlier resumable run is continued with --resume; --overwrite replaces it)")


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
                err = write_failure(e, self.path, "the lock file")
                if err is not None:
                    raise err from None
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
        self._file = f
        try:
            with writing(self.path, "the lock file"):
                f.seek(0)
                f.truncate()
                f.write(f"{os.getpid()} {self.command}\n")
                f.flush()
        except BaseException:
            self.release()
            raise
        return self

    def notice(self) -> str | None:
        """One line for a lock taken over from a killed process, else None."""
        if self.took_over is None:
            return None
        return f"{self.target}: took over the lock left by a killed process (pid {self.took_over})"

    def release(self) -> None:
        if self._file is not None:
            with contextlib.suppress(OSError):  # a read-only or failing disk: the flock goes with the file handle
                self.path.unlink(missing_ok=True)  # while still held: no one can lock a file about to vanish
            with contextlib.suppress(OSError):  # the pid line that could not be written is not what to report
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


# --------------------------------------------------------------------------- overwrite policy
def overwrite_option():
    """The ``--overwrite`` field of a config dataclass (one declaration, ``OVERWRITE_HELP``)."""
    return option(False, OVERWRITE_HELP)


@dataclass
class OutputOptions:
    """``--overwrite`` for commands whose flags are not generated from a config (synth, predict,
    train): ``recon.cliargs.add_config_arguments(parser, OutputOptions)``."""

    overwrite: bool = overwrite_option()


def _is_transient(name: str) -> bool:
    return name in (LOCK_NAME, MARKER) or name.startswith(TRANSIENT_PREFIXES) or is_atomic_temp(name)


def output_entries(folder: str | os.PathLike) -> list[str]:
    """Top-level names in ``folder`` other than recon's transient ones (sorted; [] if missing)."""
    folder = Path(folder)
    if not folder.is_dir():
        return []
    return sorted(p.name for p in folder.iterdir() if not _is_transient(p.name))


def read_marker(folder: str | os.PathLike) -> tuple[str, list[str]] | None:
    """(command, entries) of ``folder``'s ``.recon-output`` marker, None when it has none (or an
    unreadable one)."""
    try:
        data = json.loads((Path(folder) / MARKER).read_text())
        return str(data["command"]), [str(e) for e in data["entries"]]
    except (OSError, ValueError, KeyError, TypeError):
        return None


@dataclass(frozen=True)
class OutputClaim:
    """What ``command`` may do with ``folder`` (``claim_output``).

    earlier: the command whose output the folder holds (None: new, empty or not recon's);
    replaced: the entries that are not ``command``'s earlier output, to be removed before the new
    output is published (non-empty only with ``--overwrite``); what: those entries in words."""

    folder: Path
    command: str
    earlier: str | None = None
    replaced: tuple[str, ...] = ()
    what: str = ""

    def remove_replaced(self) -> None:
        """Delete the ``replaced`` entries (call it under the folder's lock, just before publishing)."""
        for name in self.replaced:
            p = self.folder / name
            if p.is_dir() and not p.is_symlink():
                shutil.rmtree(p)
            elif p.exists() or p.is_symlink():
                p.unlink()

    def mark(self, entries, into: str | os.PathLike | None = None) -> Path:
        """Write the marker: ``folder`` (or ``into``, a folder about to be renamed onto it) holds
        ``command``'s output, these top-level ``entries``."""
        return write_json_atomic(Path(into or self.folder) / MARKER,
                                 {"command": self.command, "entries": sorted(set(entries))})

    def notice(self) -> str | None:
        """One line saying what ``--overwrite`` replaced, else None."""
        if not self.replaced:
            return None
        return f"{self.folder}: --overwrite replaced {self.what} ({_names(self.replaced)})"


def _names(entries, shown: int = 3) -> str:
    entries = list(entries)
    head = ", ".join(entries[:shown])
    return head + (f" and {len(entries) - shown} more" if len(entries) > shown else "")


def claim_output(folder: str | os.PathLike, command: str, overwrite: bool = False, *, flag: str = "--out",
                 legacy: tuple[str, ...] = (), replace_own: bool = True, own_hint: str = "") -> OutputClaim:
    """The overwrite policy (module docstring) for ``command`` (e.g. ``"recon run"``) writing into
    ``folder``: an ``OutputClaim``, or a one-line ReconError naming ``flag folder`` and
    ``--overwrite`` when the folder holds something else. Writes nothing.

    legacy: file names that mark the command's output from before markers (``summary.json``);
    replace_own: False when even the command's own earlier output needs ``--overwrite`` (a
    resumable training run), with ``own_hint`` (e.g. "continue it with --resume R") in the message.
    Call it before the slow part and again under the folder's lock."""
    folder = Path(folder)
    if folder.exists() and not folder.is_dir():
        raise ReconError(f"{flag} {folder}: exists and is not a folder; pass a folder path")
    entries = output_entries(folder)
    if not entries:
        return OutputClaim(folder, command)
    marker = read_marker(folder)
    if marker is None and any((folder / n).is_file() for n in legacy):
        marker = (command, entries)
    earlier, own = marker if marker is not None else (None, [])
    others = [e for e in entries if not (earlier == command and replace_own and e in own)]
    if not others:
        return OutputClaim(folder, command, earlier)
    if earlier == command and not replace_own:
        what = f"an earlier {command} output"
    elif earlier == command:
        what = f"files {command} did not write"
    elif earlier is not None:
        what = f"the output of {earlier}"
    else:
        what = "files recon did not write"
    if not overwrite:
        listed = "" if earlier not in (None, command) else f" ({_names(others)})"
        hint = f"; {own_hint}" if own_hint and earlier == command and not replace_own else ""
        raise ReconError(f"{flag} {folder}: holds {what}{listed}{hint}; pass --overwrite to replace it, "
                         f"or choose another {flag}")
    return OutputClaim(folder, command, earlier, tuple(others), what)
