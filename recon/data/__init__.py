"""Sequence data layer: open endoscopic sequences from specs or folders.

Specs (see ``data/README.md`` for the layouts under the data root):

* ``scared/d1k1`` -> ``<root>/scared/dataset1/keyframe1`` (or ``dataset_1/keyframe_1`` as
  downloaded); ``scared/<relative path>`` is also accepted;
* ``hamlyn/<name>`` -> ``<root>/hamlyn/<name>``;
* ``synthetic/<name>`` -> ``<root>/synthetic/<name>`` (a ``recon synth`` output folder);
* any existing folder path: its layout is detected (``detect_layout``).

The data root is ``--data-root``, else ``$RECON_DATA``, else ``./data``.

This module imports only the standard library at top level (it is imported whenever
``recon.data.types`` is); the loaders are imported on use.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

from recon.errors import ReconError

SPEC_PREFIXES = ("scared", "hamlyn", "synthetic")
_SCARED_SHORT = re.compile(r"^d(?:ataset)?_?(\d+)k(?:eyframe)?_?(\d+)$", re.IGNORECASE)


def resolve_data_root(data_root: str | os.PathLike | None = None) -> Path:
    """The data root: ``data_root`` if given, else ``$RECON_DATA``, else ``./data``.

    The folder is not required to exist here; ``open_sequence`` reports a missing one.
    """
    if data_root is not None and str(data_root) != "":
        return Path(data_root).expanduser()
    env = os.environ.get("RECON_DATA")
    if env:
        return Path(env).expanduser()
    return Path("data")


def _require_root(root: Path) -> None:
    if not root.is_dir():
        raise ReconError(
            f"{root}: data root does not exist; pass --data-root DIR or set RECON_DATA "
            "(layout: data/README.md)")


def scared_keyframe_dir(scared_root: Path, dataset: int, keyframe: int) -> Path:
    """Folder of SCARED ``dataset``/``keyframe`` (the reference's 1-based keyframe numbers).

    Tries the reference's names ``datasetN/keyframeM``, then the download's
    ``dataset_N/keyframe_M``. Datasets 8 and 9 are downloaded with keyframes 0-4, which the
    reference renames 1-5: where ``dataset_N/keyframe_0`` exists, keyframe M is
    ``keyframe_{M-1}``. Raises ReconError naming the folders tried.
    """
    tried = [scared_root / f"dataset{dataset}" / f"keyframe{keyframe}"]
    dl = scared_root / f"dataset_{dataset}"
    offset = 1 if (dl / "keyframe_0").is_dir() else 0
    tried.append(dl / f"keyframe_{keyframe - offset}")
    for p in tried:
        if p.is_dir():
            return p
    raise ReconError(
        f"{tried[0]}: SCARED dataset {dataset} keyframe {keyframe} not found (also tried {tried[1]}); "
        "check --data-root and the layout in data/README.md")


def resolve_scared_folder(scared_root: Path, folder: str) -> Path:
    """A folder named as in the reference's split files (``dataset3/keyframe4``) under ``scared_root``."""
    p = scared_root / folder
    if p.is_dir():
        return p
    parts = Path(folder).parts
    m = re.fullmatch(r"dataset_?(\d+)", parts[0]) if len(parts) == 2 else None
    k = re.fullmatch(r"keyframe_?(\d+)", parts[1]) if len(parts) == 2 else None
    if m and k:
        return scared_keyframe_dir(scared_root, int(m.group(1)), int(k.group(1)))
    raise ReconError(f"{p}: sequence folder not found; check the split file and --data-root")


def _resolve_spec(spec: str, data_root) -> Path:
    p = Path(spec).expanduser()
    if p.is_dir():
        return p
    prefix, _, rest = spec.partition("/")
    if prefix not in SPEC_PREFIXES or not rest:
        if p.exists():
            raise ReconError(f"{spec}: not a folder; pass a sequence folder or a spec like scared/d1k1")
        raise ReconError(
            f"{spec}: neither an existing folder nor a known spec "
            f"(prefixes: {', '.join(p + '/' for p in SPEC_PREFIXES)}); e.g. scared/d1k1, hamlyn/rectified01, "
            "synthetic/NAME or a folder path")
    root = resolve_data_root(data_root)
    _require_root(root)
    if prefix == "scared":
        m = _SCARED_SHORT.match(rest)
        if m:
            return scared_keyframe_dir(root / "scared", int(m.group(1)), int(m.group(2)))
        return resolve_scared_folder(root / "scared", rest)
    folder = root / prefix / rest
    if not folder.is_dir():
        raise ReconError(f"{folder}: sequence {spec!r} not found under the data root; check the name "
                         "and --data-root (layout: data/README.md)")
    return folder


def detect_layout(folder: str | os.PathLike) -> str:
    """Name of the layout of ``folder``: ``scared``, ``scared-download``, ``hamlyn`` or ``folder``.

    Raises ReconError for a folder that holds no recognised layout and no images.
    """
    from recon.data.folder import list_images

    folder = Path(folder)
    if not folder.is_dir():
        raise ReconError(f"{folder}: folder not found; check the path")
    if (folder / "image_02").is_dir() or (folder / "image_03").is_dir() or folder.name in ("image_02", "image_03") \
            or (folder.name == "data" and folder.parent.name in ("image_02", "image_03")):
        return "scared"
    if (folder / "data" / "rgb.mp4").is_file() or (folder / "rgb.mp4").is_file():
        return "scared-download"
    if (folder / "color").is_dir():
        return "hamlyn"
    if list_images(folder):
        return "folder"
    raise ReconError(
        f"{folder}: empty folder (no frames and no known layout); expected images (*.png, *.jpg) with "
        "an intrinsics file, or a SCARED/Hamlyn sequence (see data/README.md)")


def open_folder(folder: str | os.PathLike, side: str = "l"):
    """Open the sequence in ``folder`` with the loader for its detected layout."""
    folder = Path(folder)
    layout = detect_layout(folder)
    if layout == "scared":
        from recon.data.scared import ScaredSequence

        return ScaredSequence(folder, side=side)
    if layout == "scared-download":
        from recon.data.scared import ScaredDownloadSequence

        return ScaredDownloadSequence(folder, side=side)
    if layout == "hamlyn":
        from recon.data.hamlyn import HamlynSequence

        return HamlynSequence(folder)
    from recon.data.folder import FolderSequence

    return FolderSequence(folder)


def open_sequence(spec: str, data_root: str | os.PathLike | None = None):
    """Open a sequence from a spec (``scared/d1k1``, ``hamlyn/NAME``, ``synthetic/NAME``) or a folder.

    Returns a ``recon.data.types.Sequence``; frames are read lazily. Bad input raises
    ReconError with a one-line message naming the file and the fix.
    """
    spec = str(spec)
    if not spec.strip():
        raise ReconError("empty sequence spec; pass e.g. --sequence scared/d1k1 or a folder path")
    return open_folder(_resolve_spec(spec, data_root))


__all__ = ["resolve_data_root", "open_sequence", "open_folder", "detect_layout", "scared_keyframe_dir",
           "resolve_scared_folder", "SPEC_PREFIXES"]
