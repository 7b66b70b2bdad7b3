"""Provenance stamped into every result file: recon's version, the git commit, the date, the
checkpoint's SHA-256. No absolute machine paths: paths are given relative to a base folder.

    from recon.provenance import provenance
    summary["provenance"] = provenance(weights="recon/assets/demo.ckpt")
"""

from __future__ import annotations

import datetime as _dt
import functools
import hashlib
import os
import subprocess
from dataclasses import dataclass
from pathlib import Path

from recon.version import __version__

_REPO = Path(__file__).resolve().parent.parent


def version() -> str:
    return __version__


@functools.lru_cache(maxsize=1)
def git_commit() -> str | None:
    """Commit of the source tree recon runs from (``+dirty`` with local changes), or None when
    it is not a git checkout (an installed wheel) or git is missing."""
    if not (_REPO / ".git").exists():
        return None
    try:
        head = subprocess.run(["git", "-C", str(_REPO), "rev-parse", "HEAD"], capture_output=True, text=True,
                              timeout=5).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(_REPO), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=5).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return None
    return (head + ("+dirty" if dirty else "")) if head else None


def sha256_file(path: str | os.PathLike, chunk: int = 1 << 20) -> str:
    """Hex SHA-256 of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(chunk), b""):
            h.update(block)
    return h.hexdigest()


def sha256_weights(path: str | os.PathLike) -> str:
    """SHA-256 of a checkpoint file, or of a weights folder (its ``*.pth`` files, by sorted name)."""
    p = Path(path)
    if p.is_file():
        return sha256_file(p)
    h = hashlib.sha256()
    for f in sorted(p.glob("*.pth")):
        h.update(f.name.encode() + b"\0" + bytes.fromhex(sha256_file(f)))
    return h.hexdigest()


def display_path(path: str | os.PathLike | None, base: str | os.PathLike | None = None) -> str | None:
    """``path`` relative to ``base`` (default: the working directory), else relative to the recon
    source tree, else just its name: result files never carry absolute machine paths."""
    if path is None:
        return None
    p = Path(path).expanduser()
    if not p.is_absolute():
        return p.as_posix()
    for b in ([Path(base)] if base is not None else []) + [Path.cwd(), _REPO]:
        try:
            return p.resolve().relative_to(Path(b).resolve()).as_posix()
        except ValueError:
            continue
    return p.name


def path_from(path: str | os.PathLike, folder: str | os.PathLike) -> str:
    """``path`` relative to ``folder`` (POSIX separators): a file in ``folder`` that names ``path``
    this way resolves it from any working directory. Just the name where no relative path exists
    (another drive)."""
    try:
        return Path(os.path.relpath(Path(path).resolve(), Path(folder).resolve())).as_posix()
    except ValueError:
        return Path(path).name


@dataclass(frozen=True)
class Provenance:
    """Where a result came from: recon's version and commit, the date (UTC), the weights used
    (a path as ``display_path`` shows it, and their SHA-256) and, for adapted weights, the
    weights they were adapted from."""

    recon_version: str
    git_commit: str | None
    date: str
    weights: str | None = None
    weights_sha256: str | None = None
    adapted: bool = False  # the weights are an adaptation (``adapted_from*`` written)
    adapted_from: str | None = None
    adapted_from_sha256: str | None = None

    @classmethod
    def now(cls, weights: str | os.PathLike | None = None, weights_sha256: str | None = None,
            weights_label: str | None = None) -> Provenance:
        """weights_label: how to name the weights (``recon.checkpoints.weights_label``), else
        ``display_path(weights)``."""
        date = _dt.datetime.now(_dt.timezone.utc).replace(microsecond=0).isoformat()
        if weights is None:
            return cls(version(), git_commit(), date)
        return cls(version(), git_commit(), date, weights_label or display_path(weights),
                   weights_sha256 or sha256_weights(weights))

    def to_dict(self) -> dict:
        d = {"recon_version": self.recon_version, "git_commit": self.git_commit, "date": self.date}
        if self.weights is not None:
            d.update(weights=self.weights, weights_sha256=self.weights_sha256)
        if self.adapted:
            d.update(adapted_from=self.adapted_from, adapted_from_sha256=self.adapted_from_sha256)
        return d


def provenance(weights: str | os.PathLike | None = None, weights_sha256: str | None = None) -> dict:
    """The provenance block of a result file (``Provenance.now(...).to_dict()``)."""
    return Provenance.now(weights, weights_sha256).to_dict()
