"""File output: atomic writes, writes the system refuses, and publishing several entries at once.

* ``atomic_path`` / ``write_*_atomic``: write to a temporary name in the same folder, then rename,
  so a kill or Ctrl-C never leaves a half-written file under the final name.
* ``writing(path, what)``: the one place that turns a write the system refused (disk full, quota,
  read-only file system, permissions, I/O error) into a one-line ``WriteError`` naming the path,
  what was being written and the fix; ``writer_failed`` does the same for writers that fail
  without an errno (rerun's file writer thread, Open3D, OpenCV's video writer).
* ``write_image``: OpenCV-encoded images written by Python, so a full disk raises ``OSError``.
* ``replace_together``: move staged entries into place, all or none (a failed rename undoes the
  ones before it).
"""

from __future__ import annotations

import contextlib
import errno
import json
import os
import re
import shutil
import tempfile
from pathlib import Path
from typing import Any, Callable, Iterator, Sequence

from recon.errors import ReconError


CACHE_ENV = "RECON_CACHE"


def cache_root() -> Path:
    """recon's cache folder: ``$RECON_CACHE``, default ``~/.cache/recon`` (adapted weights,
    exported inference models, engine choices)."""
    return Path(os.environ.get(CACHE_ENV) or Path.home() / ".cache" / "recon")


def current_umask() -> int:
    """The process umask (read by setting and restoring it)."""
    mask = os.umask(0)
    os.umask(mask)
    return mask


def fsync_path(path: str | os.PathLike) -> None:
    """Flush a file's (or a folder's) data to the disk; an error the disk reports raises OSError."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, suffix: str | None = None, durable: bool = False) -> Iterator[Path]:
    """Yield a temporary path next to ``path``; rename it onto ``path`` if the block succeeds.

    ``suffix`` defaults to the final suffix so writers that pick a format from the extension
    (Open3D, OpenCV, numpy) still work. ``durable``: fsync the file before the rename and the
    folder after it (checkpoints: the file under the final name is complete on the disk, and a
    write error the disk reports late, at fsync, still fails here, before ``path`` is replaced).
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=suffix if suffix is not None else path.suffix, dir=path.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        if tmp_path.exists():  # mkstemp creates 0600; published files get the umask's permissions
            os.chmod(tmp_path, 0o666 & ~current_umask())
            if durable:
                fsync_path(tmp_path)
        os.replace(tmp_path, path)
        if durable:
            with contextlib.suppress(OSError):  # not every file system can fsync a folder
                fsync_path(path.parent)
    finally:
        if tmp_path.exists():
            tmp_path.unlink()


_TEMP_NAME = re.compile(r"\.(?P<name>.+)\.[A-Za-z0-9_]{8}(?P<suffix>\.[^.]*)?")


def is_atomic_temp(name: str) -> bool:
    """Whether a file name is one of ``atomic_path``'s temporary names (``.latest.ckpt.x1y2z3w4.ckpt``)."""
    m = _TEMP_NAME.fullmatch(name)
    return bool(m) and (m.group("suffix") or "") == Path(m.group("name")).suffix


def remove_stale_temps(folder: str | os.PathLike, recursive: bool = True) -> list[Path]:
    """Delete ``atomic_path`` temporaries under ``folder`` (left by a killed process; call it
    only while no other process writes there, e.g. under a run-folder lock). Returns them."""
    folder = Path(folder)
    if not folder.is_dir():
        return []
    removed = []
    for p in (folder.rglob(".*") if recursive else folder.glob(".*")):
        if p.is_file() and not p.is_symlink() and is_atomic_temp(p.name):
            p.unlink(missing_ok=True)
            removed.append(p)
    return removed


def write_atomic(path: str | os.PathLike, writer: Callable[[Path], Any]) -> Path:
    """Call ``writer(tmp_path)`` and move the result onto ``path``. Returns ``path``."""
    with atomic_path(path) as tmp:
        writer(tmp)
    return Path(path)


def write_text_atomic(path: str | os.PathLike, text: str) -> Path:
    return write_atomic(path, lambda p: p.write_text(text))


def write_json_atomic(path: str | os.PathLike, obj: Any) -> Path:
    return write_text_atomic(path, json.dumps(obj, indent=2, sort_keys=False) + "\n")


def save_npy_atomic(path: str | os.PathLike, array) -> Path:
    import numpy as np

    def _w(p: Path) -> None:
        with open(p, "wb") as f:
            np.save(f, array)

    return write_atomic(path, _w)


def save_npz_atomic(path: str | os.PathLike, **arrays) -> Path:
    import numpy as np

    def _w(p: Path) -> None:
        with open(p, "wb") as f:
            np.savez_compressed(f, **arrays)

    return write_atomic(path, _w)


def write_image(path: str | os.PathLike, image, params: Sequence[int] = ()) -> Path:
    """Encode ``image`` (what ``cv2.imwrite`` takes) by ``path``'s extension and write the bytes
    with Python: a full disk raises OSError (ENOSPC) instead of ``cv2.imwrite``'s bare False and
    libpng's line on stderr. The same bytes as ``cv2.imwrite(path, image, params)``."""
    import cv2  # lazy like every OpenCV user in recon: recon.io is imported by the CLI's start-up path

    ok, buf = cv2.imencode(Path(path).suffix or ".png", image, list(params))
    if not ok:
        raise ValueError(f"{path}: OpenCV could not encode a {image.dtype} image of shape {image.shape}")
    Path(path).write_bytes(buf)
    return Path(path)


# --------------------------------------------------------------------------- refused writes
# errno -> (how it reads, what the user does about it): the failures that are the user's to fix.
DISK_ERRORS: dict[int, tuple[str, str]] = {
    errno.ENOSPC: ("no space left on device", "free space"),
    errno.EDQUOT: ("disk quota exceeded", "free space within the quota"),
    errno.EROFS: ("read-only file system", "make it writable"),
    errno.EACCES: ("permission denied", "check the folder's permissions"),
    errno.EPERM: ("operation not permitted", "check the folder's permissions"),
    errno.EIO: ("input/output error", "check the disk"),
    errno.EFBIG: ("file too large", "use a file system that allows larger files"),
}
DEFAULT_TAIL = "or choose another --out"


class WriteError(ReconError):
    """A write the system refused: ``errno``, the ``path`` and ``what`` was being written, in a
    one-line message (``write_message``)."""

    def __init__(self, message: str, path: str | os.PathLike, what: str, errno_: int | None):
        super().__init__(message)
        self.path, self.what, self.errno = Path(path), what, errno_


def write_message(reason: str, path: str | os.PathLike, what: str, remedy: str, tail: str = DEFAULT_TAIL) -> str:
    """``no space left on device while writing out/.recon-partial-1/mesh.ply (the mesh); free
    space or choose another --out``: the path as the command holds it (relative when --out is)."""
    return f"{reason} while writing {Path(path).as_posix()} ({what}); {remedy} {tail}"


def write_failure(exc: OSError, path: str | os.PathLike, what: str, tail: str = DEFAULT_TAIL) -> WriteError | None:
    """The ``WriteError`` for ``exc`` raised while writing ``path``, or None when its errno is not
    one of ``DISK_ERRORS`` (then it is a bug, and keeps its traceback)."""
    known = DISK_ERRORS.get(exc.errno)
    if known is None:
        return None
    return WriteError(write_message(known[0], path, what, known[1], tail), path, what, exc.errno)


@contextlib.contextmanager
def writing(path: str | os.PathLike, what: str, tail: str = DEFAULT_TAIL) -> Iterator[None]:
    """``with writing(out / "mesh.ply", "the mesh"):`` -- an OSError of ``DISK_ERRORS`` inside the
    block becomes a ``WriteError`` naming ``path`` and ``what``, ending with the remedy and
    ``tail`` (how else to go on: ``or choose another --out``). The innermost block names the file."""
    try:
        yield
    except OSError as exc:
        err = write_failure(exc, path, what, tail)
        if err is None:
            raise
        raise err from exc


PROBE_BYTES = 1 << 20


def probe_write(folder: str | os.PathLike, size: int = PROBE_BYTES) -> OSError | None:
    """What writing ``size`` bytes into ``folder`` fails with now (the probe file is removed), or
    None when it works: the errno of a writer that failed without saying it."""
    try:
        fd, tmp = tempfile.mkstemp(prefix=".recon-probe-", dir=folder)
    except OSError as exc:
        return exc
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(b"\0" * size)
            f.flush()
            os.fsync(f.fileno())
        return None
    except OSError as exc:
        return exc
    finally:
        with contextlib.suppress(OSError):
            os.unlink(tmp)


def writer_failed(path: str | os.PathLike, what: str, cause: str, tail: str = DEFAULT_TAIL) -> ReconError:
    """The error for a writer that failed without an errno (``cause``: what it said): the
    ``WriteError`` of ``probe_write`` in its folder when that fails, else a one-line ReconError."""
    path = Path(path)
    probe = probe_write(path.parent)
    if probe is not None:
        err = write_failure(probe, path, what, tail)
        if err is not None:
            return err
    return ReconError(f"could not write {path.as_posix()} ({what}: {cause}); check free space and permissions "
                      f"{tail}")


# --------------------------------------------------------------------------- publishing
def replace_together(moves: Sequence[tuple[Path, Path]], remove: Sequence[Path] = (),
                     backup_dir: Path | None = None) -> None:
    """Move every ``(src, dst)`` of ``moves`` onto ``dst`` and take away the ``remove`` paths, all
    or none: existing destinations and ``remove`` are first renamed into ``backup_dir`` (a new
    folder on the same file system; default: a hidden folder beside each destination), then the
    sources into place. If a rename fails, the ones done are undone in reverse order and the
    error is re-raised; on success the backups are deleted. Files and folders alike."""
    backups: list[tuple[Path, Path]] = []  # (original place, backup)
    moved: list[tuple[Path, Path]] = []  # (src, dst)
    made: list[Path] = []
    if backup_dir is not None:
        backup_dir.mkdir()
        made.append(backup_dir)

    def backup_of(i: int, dst: Path) -> Path:
        if backup_dir is not None:
            return backup_dir / str(i)
        made.append(Path(tempfile.mkdtemp(prefix=f".{dst.name}.old-", dir=dst.parent)))
        return made[-1] / "old"

    try:
        targets = list(dict.fromkeys([Path(d) for _, d in moves] + [Path(r) for r in remove]))
        for i, dst in enumerate(targets):
            if dst.exists() or dst.is_symlink():
                b = backup_of(i, dst)
                os.replace(dst, b)
                backups.append((dst, b))
        for src, dst in moves:
            os.replace(src, dst)
            moved.append((Path(src), Path(dst)))
    except BaseException:
        for src, dst in reversed(moved):
            with contextlib.suppress(OSError):
                os.replace(dst, src)
        for dst, b in reversed(backups):
            with contextlib.suppress(OSError):
                os.replace(b, dst)
        for d in reversed(made):  # only emptied ones: a backup that could not go back stays
            with contextlib.suppress(OSError):
                d.rmdir()
        raise
    for d in made:
        shutil.rmtree(d, ignore_errors=True)
