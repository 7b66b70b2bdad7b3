"""Atomic file output: write to a temporary name in the same folder, then rename.

A kill or Ctrl-C therefore never leaves a half-written file under the final name.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import tempfile
from pathlib import Path
from typing import Any, Callable, Iterator


def current_umask() -> int:
    """The process umask (read by setting and restoring it)."""
    mask = os.umask(0)
    os.umask(mask)
    return mask


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike, suffix: str | None = None) -> Iterator[Path]:
    """Yield a temporary path next to ``path``; rename it onto ``path`` if the block succeeds.

    ``suffix`` defaults to the final suffix so writers that pick a format from the extension
    (Open3D, OpenCV, numpy) still work.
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
        os.replace(tmp_path, path)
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
