"""One validation layer for what users type: numbers, output folders and output files.

Every command (run, predict, train, eval-*, synth, export-gt) checks its numbers and output
paths with these functions *before* it writes anything, so a bad value fails with the same
one-line ``ReconError`` everywhere (``name`` is the flag or config key the user typed):

    positive("--voxel-size", 0.5)          # finite and > 0, or ReconError
    at_least("--samples", 0, 1)            # integer >= 1
    out = output_folder("--out", "runs/x", create=False)   # a folder we can create and write
    writable_file("--json", "r.json")      # a file path whose folder is writable

``None`` passes every number check (the caller's "derive it" default) unless ``required``.
"""

from __future__ import annotations

import math
import os
import tempfile
from numbers import Real
from pathlib import Path
from typing import Any, Callable

from recon.errors import ReconError


# --------------------------------------------------------------------------- numbers
def _number(name: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, Real):
        raise ReconError(f"{name} {value!r}: must be a number")
    if not math.isfinite(float(value)):
        raise ReconError(f"{name} {value}: must be a finite number")
    return float(value)


def finite(name: str, value: Any, required: bool = False) -> Any:
    """``value`` if it is a finite number (or None and not ``required``), else ReconError."""
    if value is None and not required:
        return None
    _number(name, value)
    return value


def positive(name: str, value: Any, required: bool = False, unit: str = "") -> Any:
    """``value`` if it is a finite number > 0 (or None and not ``required``)."""
    if value is None and not required:
        return None
    if not _number(name, value) > 0:
        raise ReconError(f"{name} {value}: must be a positive number{' (' + unit + ')' if unit else ''}")
    return value


def non_negative(name: str, value: Any, required: bool = False) -> Any:
    """``value`` if it is a finite number >= 0 (or None and not ``required``)."""
    if value is None and not required:
        return None
    if not _number(name, value) >= 0:
        raise ReconError(f"{name} {value}: must be a number >= 0")
    return value


def at_least(name: str, value: Any, minimum: int, required: bool = False) -> Any:
    """``value`` if it is an integer >= ``minimum`` (or None and not ``required``)."""
    if value is None and not required:
        return None
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise ReconError(f"{name} {value}: must be an integer >= {minimum}")
    return value


def in_range(name: str, value: Any, lo: float, hi: float, required: bool = False) -> Any:
    """``value`` if it is a finite number in [lo, hi] (or None and not ``required``)."""
    if value is None and not required:
        return None
    if not lo <= _number(name, value) <= hi:
        raise ReconError(f"{name} {value}: must be in {lo:g}-{hi:g}")
    return value


def check_fields(cfg: Any, rules: dict[str, Callable[[str, Any], Any]], prefix: str = "") -> None:
    """Apply ``rules`` ({dotted field path: check(name, value)}) to a nested dataclass.

    The name in a message is ``prefix + path`` (e.g. ``data.batch_size`` for a config key)."""
    for path, check in rules.items():
        value = cfg
        for part in path.split("."):
            value = getattr(value, part)
        check(prefix + path, value)


# --------------------------------------------------------------------------- paths
def _can_write_in(folder: Path) -> str | None:
    """None if a file can be created in the existing folder ``folder``, else the reason.

    A real probe (create and delete a temporary file): ``os.access`` says yes to root on
    read-only file systems and to anyone on folders that refuse files (/sys, /proc)."""
    try:
        with tempfile.TemporaryFile(dir=folder):
            pass
    except OSError as exc:
        return exc.strerror or type(exc).__name__
    return None


def _nearest_existing(path: Path) -> Path:
    p = path
    while not p.exists() and not p.is_symlink() and p != p.parent:
        p = p.parent
    return p


def _check_writable_folder(label: str, folder: Path) -> None:
    """ReconError (starting with ``label``) unless files can be created in ``folder`` once the
    missing part of it is made."""
    base = _nearest_existing(folder)
    if not base.is_dir():
        raise ReconError(f"{label}: {base} is a file, so nothing can be made under it; pass another path")
    reason = _can_write_in(base)
    if reason is not None:
        what = "the folder" if base == folder else f"{base}"
        raise ReconError(f"{label}: cannot write into {what} ({reason}); pass a path in a writable folder")


def output_folder(name: str, path: str | os.PathLike, create: bool = True) -> Path:
    """``path`` as a folder that outputs can be written into, or ReconError naming it.

    Refused: an existing file, a path under a file, a folder (or, when missing, its nearest
    existing parent) that no file can be created in. ``create``: make the folder now (else it
    is only checked, and nothing is written)."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise ReconError(f"{name} {path}: exists and is not a folder; pass a folder path")
    _check_writable_folder(f"{name} {path}", path)
    if create:
        try:
            path.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise ReconError(f"{name} {path}: cannot create the output folder ({exc.strerror}); "
                             "pass a writable folder") from None
    return path


def writable_file(name: str, path: str | os.PathLike, suffixes: tuple[str, ...] = (),
                  example: str = "result.json") -> Path:
    """``path`` as an output file that can be (re)written, or ReconError naming it.

    Refused: an existing folder, a path under a file, a folder no file can be created in, a
    suffix not in ``suffixes`` (when given, e.g. ``(".png",)``). ``example``: the file name the
    message suggests inside a folder given by mistake. Nothing is written."""
    path = Path(path)
    if path.is_dir():
        raise ReconError(f"{name} {path}: is a folder; pass a file path such as {path / example}")
    if suffixes and path.suffix.lower() not in suffixes:
        raise ReconError(f"{name} {path}: must end in {' or '.join(suffixes)}")
    _check_writable_folder(f"{name} {path}", path.parent)
    return path
