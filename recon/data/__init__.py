"""Sequence data layer: open endoscopic sequences from specs or folders.

Specs (see ``data/README.md`` for the layouts under the data root):

* ``scared/d1k1`` -> ``<root>/scared/dataset1/keyframe1`` (or ``dataset_1/keyframe_1`` as
  downloaded); ``scared/<relative path>`` is also accepted;
* ``hamlyn/<name>`` -> ``<root>/hamlyn/<name>``;
* ``synthetic/<name>`` -> ``<root>/synthetic/<name>`` (a ``recon synth`` output folder);
* any existing folder path: its layout is detected (``detect_layout``);
* a video file (``.mp4``, ``.avi``, ``.mov``, ``.mkv``; ``recon.data.video``) or one image file.

``open_sequence(spec, intrinsics=...)`` replaces a sequence's own calibration, for every layout
(formats: ``recon.data.intrinsics``); frames are undistorted when distortion coefficients are
known, unless ``undistort=False``.

The data root is ``--data-root``, else ``$RECON_DATA``, else ``./data``.

This module imports only the standard library at top level (it is imported whenever
``recon.data.types`` is); the loaders are imported on use.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

from recon.errors import ReconError
from recon.lock import read_marker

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


def _is_video(path: Path) -> bool:
    from recon.data.video import VIDEO_SUFFIXES  # local: start-up (OpenCV)

    return path.suffix.lower() in VIDEO_SUFFIXES


def _is_image(path: Path) -> bool:
    from recon.data.folder import IMAGE_SUFFIXES  # local: start-up (OpenCV)

    return path.suffix.lower() in IMAGE_SUFFIXES


def _resolve_spec(spec: str, data_root) -> Path:
    """The folder or file (video, image) a spec names."""
    p = Path(spec).expanduser()
    if p.is_dir() or (p.is_file() and (_is_video(p) or _is_image(p))):
        return p
    prefix, _, rest = spec.partition("/")
    if prefix not in SPEC_PREFIXES or not rest:
        if p.exists():
            raise ReconError(f"{spec}: not a folder, video (.mp4, .avi, .mov, .mkv) or image; pass a sequence "
                             "folder, a video file or a spec like scared/d1k1")
        raise ReconError(
            f"{spec}: neither an existing folder or video nor a known spec "
            f"(prefixes: {', '.join(p + '/' for p in SPEC_PREFIXES)}); e.g. scared/d1k1, hamlyn/rectified01, "
            "synthetic/NAME, a folder or a video path")
    root = resolve_data_root(data_root)
    _require_root(root)
    if prefix == "scared":
        m = _SCARED_SHORT.match(rest)
        if m:
            return scared_keyframe_dir(root / "scared", int(m.group(1)), int(m.group(2)))
        return resolve_scared_folder(root / "scared", rest)
    target = root / prefix / rest
    if target.is_file() and _is_video(target):
        return target
    if not target.is_dir():
        raise ReconError(f"{target}: sequence {spec!r} not found under the data root; check the name "
                         "and --data-root (layout: data/README.md)")
    return target


def _single_video(folder: Path) -> Path | None:
    """The one video file of a folder that holds no images (e.g. ``recon synth --format video``)."""
    videos = [p for p in folder.iterdir() if p.is_file() and _is_video(p) and not p.name.startswith(".")]
    return videos[0] if len(videos) == 1 else None


def detect_layout(folder: str | os.PathLike) -> str:
    """Name of the layout of ``folder``: ``scared``, ``scared-download``, ``hamlyn``, ``folder``,
    ``video`` (a video file, or a folder whose only frames are one video file) or ``image``.

    Raises ReconError for a path that holds no recognised layout and no images.
    """
    from recon.data.folder import list_images  # local: start-up (OpenCV)

    folder = Path(folder)
    if folder.is_file():
        if _is_video(folder):
            return "video"
        if _is_image(folder):
            return "image"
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
    if _single_video(folder) is not None:
        return "video"
    raise ReconError(f"{folder}: {_what_folder_holds(folder)}; expected images (*.png, *.jpg) with an "
                     "intrinsics file, a video file, or a SCARED/Hamlyn sequence (see data/README.md)")


def _what_folder_holds(folder: Path) -> str:
    """Why ``folder`` is no sequence, in words: empty, another recon command's output, or what it holds."""
    marker = read_marker(folder)
    if marker is not None:
        return f"the output of {marker[0]}, not a sequence"
    names = sorted(p.name for p in folder.iterdir() if not p.name.startswith("."))
    if not names:
        return "empty folder (no images, no video and no known layout)"
    shown = ", ".join(names[:4]) + (f" and {len(names) - 4} more" if len(names) > 4 else "")
    return f"no images, no video and no known layout (it holds {shown})"


def _override_intrinsics(seq, intrinsics) -> None:
    """Replace the calibration a sequence read itself by ``intrinsics`` (spec or Intrinsics)."""
    from recon.data.intrinsics import resolve_intrinsics  # local: start-up (OpenCV)

    w, h = seq.calibration.size
    seq.intrinsics, seq.intrinsics_source = resolve_intrinsics(intrinsics, Path("."), (), w, h, None)


def open_folder(folder: str | os.PathLike, side: str = "l", intrinsics=None, undistort: bool = True,
                require_intrinsics: bool = True):
    """Open the sequence in ``folder`` (or the video / image file) with the loader for its layout.

    intrinsics: a spec (file or ``fx,fy,cx,cy``) or ``Intrinsics`` replacing the sequence's own;
    undistort: undistort frames when distortion coefficients are known; require_intrinsics=False
    lets a plain folder or video without intrinsics open (``calibration`` None).
    """
    folder = Path(folder)
    layout = detect_layout(folder)
    if layout == "video":
        from recon.data.video import VideoSequence

        video = folder if folder.is_file() else _single_video(folder)
        return VideoSequence(video, intrinsics=intrinsics, undistort=undistort, require_intrinsics=require_intrinsics)
    if layout in ("folder", "image"):
        from recon.data.folder import FolderSequence

        return FolderSequence(folder, intrinsics=intrinsics, undistort=undistort,
                              require_intrinsics=require_intrinsics)
    if layout == "hamlyn":
        from recon.data.hamlyn import HamlynSequence

        return HamlynSequence(folder, intrinsics=intrinsics, undistort=undistort)
    if layout == "scared":
        from recon.data.scared import ScaredSequence as loader
    else:
        from recon.data.scared import ScaredDownloadSequence as loader
    seq = loader(folder, side=side)
    seq.undistort = undistort
    if intrinsics is not None:
        _override_intrinsics(seq, intrinsics)
    return seq


def open_sequence(spec: str, data_root: str | os.PathLike | None = None, intrinsics=None, undistort: bool = True,
                  require_intrinsics: bool = True, *, right: str | None = None, stereo: str | None = None,
                  stereo_calib: str | None = None):
    """Open a sequence from a spec (``scared/d1k1``, ``hamlyn/NAME``, ``synthetic/NAME``), a folder
    or a video file.

    intrinsics: ``--intrinsics`` (a file, ``fx,fy,cx,cy``, or an ``Intrinsics``), replacing the
    sequence's own calibration for every layout; undistort: undistort frames when distortion
    coefficients are known (``Sequence.frame``); require_intrinsics=False opens plain folders and
    videos that have none (``calibration`` None; for ``recon predict``).
    right / stereo / stereo_calib: a stereo scope's right view (``--right`` FOLDER|VIDEO, or
    ``--stereo side-by-side|top-bottom`` for frames holding both) and its calibration
    (``--stereo-calib``), attached for the stereo scale (``recon.data.stereo_input.open_stereo``).
    Returns a ``recon.data.types.Sequence``; frames are read lazily. Bad input raises
    ReconError with a one-line message naming the file and the fix.
    """
    spec = str(spec)
    if not spec.strip():
        raise ReconError("empty sequence spec; pass e.g. --sequence scared/d1k1, a folder or a video path")
    if right is not None or stereo is not None or stereo_calib is not None:
        from recon.data.stereo_input import check_stereo_options, open_stereo

        check_stereo_options(right, stereo, stereo_calib)  # before resolving: the flags alone can be wrong
        return open_stereo(_resolve_spec(spec, data_root), right=right, layout=stereo, calibration=stereo_calib,
                           intrinsics=intrinsics, undistort=undistort)
    return open_folder(_resolve_spec(spec, data_root), intrinsics=intrinsics, undistort=undistort,
                       require_intrinsics=require_intrinsics)


__all__ = ["resolve_data_root", "open_sequence", "open_folder", "detect_layout", "scared_keyframe_dir",
           "resolve_scared_folder", "SPEC_PREFIXES"]
