"""Evaluation pipelines behind ``recon eval-depth``, ``eval-pose``, ``eval-pointcloud`` and
``export-gt``: read predictions and ground truth from the formats users hold, pair their frames,
and evaluate them with ``recon.evaluation`` (the one evaluation API, shared with ``recon run``,
training validation and the ablation). Results are plain JSON-serialisable dicts; the CLI
writes them atomically.

Inputs
------
Predicted depth ``pred``: a ``.npy`` stack (N, h, w) (or (N, 1, h, w)), or an ``.npz`` (key
``depth``, ``disp``, ``data`` or ``arr_0``; optional ``frames``); a ``recon predict`` output
folder (``depth.npy``, or ``disp.npy`` with ``pred_kind="sigmoid"``); a ``recon run`` output
folder (``depth.npz``: ``depth`` with the evaluated frame indices ``frames``, so keyframe-only
runs are paired with their GT frames; else ``depth/*.png`` 16-bit in steps of the run's
``summary.json`` ``units.depth_png_unit`` (0.01 mm, or 1e-4 relative units; without a summary the
``depth unit`` text chunk each PNG carries), sorted by name). ``pred_kind``: ``depth``, ``sigmoid`` (DepthNet's disparity) or ``disparity`` (the
reference's ``--save_pred_disps`` file: scaled disparity, 1/depth); disparities are resized
to the GT size as disparity and then inverted (the reference's order).

GT depth ``gt``: a ``.npy`` stack (N, H, W) mm, an ``.npz`` with key ``data`` or ``arr_0``
(the reference's ``gt_depths.npz``, also what ``export_gt`` writes), or a sequence spec /
folder opened with ``recon.data.open_sequence`` (``scared/d1k1``, ``synthetic/<name>``, a path).

Trajectories: ``recon.trajectory.read_trajectory`` files (TUM in m / s, KITTI in m, ``.npy`` /
``.npz`` (N, 4, 4) mm camera-to-world, or relative motions (N-1, 4, 4) with ``relative`` /
``gt_relative``, entry i mapping camera i into camera i+1: ``recon predict``'s ``poses.npy``,
the reference's / ``export_gt``'s GT pose exports), ``recon run`` folders (``trajectory.txt``),
``recon predict`` folders (``poses.npy``, always relative), or a sequence with GT poses (its
frames timed at ``fps``). Pairing: two trajectories that both carry timestamps from files are
associated by timestamp as evo does (``recon.trajectory.associate``, ``t_max_diff`` s); a
sequence's frame-rate clock is used only when the lengths differ; otherwise the lengths must
be equal and poses pair by index.

Outputs: ``DEPTH_JSON_KEYS``, ``POSE_JSON_KEYS``, ``POINTCLOUD_JSON_KEYS`` and
``MESH_JSON_KEYS`` (documented again in each command's ``--help``). Each result holds a
``units`` block mapping its metrics to their units (``recon.metrics.METRIC_UNITS``: lengths in
mm, the GT's unit; ``ate_sim3_m`` in metres as evo prints it); the tables print a unit column.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import Iterator

import numpy as np

from pipelines.run_plan import MM
from recon import metrics as M
from recon.cliargs import option
from recon.data.scared import open_split
from recon.data.video import VIDEO_SUFFIXES
from recon.errors import ReconError
from recon.evaluation import (DEFAULT_CROP_MARGIN_MM, DEFAULT_SURFACE_SAMPLES, POINTCLOUD_UNITS,
                              SNIPPET_TRACK_LENGTH, DepthEvaluator, DepthProtocol, PoseEvalResult, SurfaceEvalResult,
                              pose_metrics, surface_metrics)
from recon.io import save_npz_atomic
from recon.lock import read_marker
from recon.plots import draw_trajectories, write_png
from recon.pngtext import png_text
from recon.progress import progress_bar
from recon.validate import writable_file
from recon.stats import ci95, paired_tests
from recon.trajectory import (DEFAULT_MAX_DIFF_S, NOMINAL_FPS, Trajectory, associate, check_poses, motions_from_trajectory,
                              read_trajectory, sequence_timestamps, write_tum)
from recon import validate as V

DEPTH_JSON_KEYS = (*M.DEPTH_METRICS, "n_frames", "n_frames_total", "n_frames_excluded", "per_frame",
                   "warnings", "protocol", "units", "compare", "settings")
DEPTH_PER_FRAME_KEYS = ("frame", *M.DEPTH_METRICS, "scale", "n_valid", "n_excluded", "n_nonfinite")
POSE_JSON_KEYS = (*(f.name for f in fields(PoseEvalResult)), "units", "association", "plot", "settings")
POSE_PER_SNIPPET_KEYS = ("start", "n_positions", "ate", "re", "scale")
POINTCLOUD_JSON_KEYS = ("mode", *M.POINTCLOUD_METRICS, "n_frames", "n_frames_total", "n_frames_excluded",
                        "per_frame", "warnings", "protocol", "units", "settings")
POINTCLOUD_PER_FRAME_KEYS = ("frame", *M.POINTCLOUD_METRICS, "scale", "n_valid", "n_excluded", "n_nonfinite")
MESH_JSON_KEYS = ("mode", *(f.name for f in fields(SurfaceEvalResult)), "units", "settings")

GT_FORMATS = ("GT depth in mm: a .npy stack (N, H, W), an .npz with key 'data' (`recon export-gt`, the reference's "
              "gt_depths.npz) or a sequence with GT depth (scared/d1k1, synthetic/NAME, a SCARED folder)")
POSE_GT_FORMATS = ("GT poses: a TUM or KITTI file, a .npy/.npz (N, 4, 4) array (`recon export-gt --poses`) or a "
                   "sequence with GT poses (scared/d1k1, synthetic/NAME, a SCARED folder)")
PRED_DEPTH_KEYS = ("depth", "disp", "data", "arr_0")
GT_DEPTH_KEYS = ("data", "arr_0")
MESH_SUFFIXES = (".ply", ".obj", ".off", ".stl", ".glb")


# --------------------------------------------------------------------------- configs
def _min_depth_option():
    return option(DepthProtocol.min_depth, "GT valid above this (mm); predictions clamped to it")


def _max_depth_option():
    return option(DepthProtocol.max_depth, "GT valid below this (mm); 150 SCARED/Hamlyn, 180 SERV-CT")


def _median_scaling_option():
    return option(DepthProtocol.median_scaling, "per-frame median(gt) / median(pred) scale (--no-median-scaling: "
                  "compare absolute depths)")


def _data_root_option():
    return option(None, "data root for sequence specs", default_text="$RECON_DATA, else ./data")


def _progress_option():
    return option(True, "a progress bar over the frames (drawn only when stderr is a terminal)")


def _undistort_option():
    return option(True, "a sequence's GT undistorted like recon's inputs (when its calibration has distortion "
                  "coefficients, as recon predict / run undistort their frames); --no-undistort: as stored, the "
                  "reference's protocol")


# --pred-kind has its own spellings on the command line (--disp, --scaled-disp: recon.commands.eval_depth)
PRED_KIND_HELP = "depth | sigmoid (DepthNet's disparity) | disparity (scaled, the reference's saved file)"


@dataclass
class DepthEvalConfig:
    """``recon eval-depth``'s settings; each field declares its flag (``recon.cliargs``)."""

    pred: str = option(help="predicted depth: .npy/.npz stack or recon predict/run output folder")
    gt: str = option(help="GT depth: .npy stack, .npz (key data) or sequence spec (scared/d1k1, folder)")
    min_depth: float = _min_depth_option()
    max_depth: float = _max_depth_option()
    median_scaling: bool = _median_scaling_option()
    pred_kind: str = option("depth", PRED_KIND_HELP, cli=False)
    compare: str | None = option(None, "second prediction (same kind): paired t-test and Wilcoxon p-values per "
                                 "metric", metavar="P2")
    data_root: str | None = _data_root_option()
    undistort: bool = _undistort_option()
    progress: bool = _progress_option()

    @property
    def protocol(self) -> DepthProtocol:
        return DepthProtocol(self.min_depth, self.max_depth, self.median_scaling)


@dataclass
class PoseEvalConfig:
    """``recon eval-pose``'s settings; each field declares its flag (``recon.cliargs``)."""

    pred: str = option(help="predicted trajectory (TUM, KITTI, .npy/.npz, run/predict folder)")
    gt: str = option(help="GT trajectory (TUM, KITTI, .npy/.npz, or sequence spec with GT poses)")
    snippet: int | None = option(None, "positions per full snippet window (the reference's track_length)",
                                 default_text=str(SNIPPET_TRACK_LENGTH))
    relative: bool = option(False, "--pred array holds relative motions (recon predict's poses.npy)")
    gt_relative: bool = option(False, "--gt array holds relative motions (reference / export-gt pose exports)")
    t_max_diff: float = option(DEFAULT_MAX_DIFF_S, "association by timestamp: max difference in seconds "
                               "(evo's default)")
    fps: float | None = option(None, "frame rate giving a sequence's GT frames their timestamps",
                               default_text=f"the sequence's own: a video's, a synthetic tree's, else {NOMINAL_FPS:g}; "
                                            "the clock recon run uses")
    allow_subset: bool = option(False, "evaluate the associated poses even when fewer than 90 % of the predicted "
                                "poses find a GT pose (refused otherwise: a clock mismatch would evaluate a silent "
                                "subset)")
    plot: str | None = option(None, "draw the Sim(3)-aligned trajectories (top and side views) into this PNG",
                              metavar="OUT.png")
    data_root: str | None = _data_root_option()


@dataclass
class PointCloudEvalConfig:
    """``recon eval-pointcloud``'s settings; each field declares its flag (``recon.cliargs``)."""

    pred: str = option(help="predicted depth (as eval-depth), or a mesh / point cloud (.ply/.obj)")
    gt: str = option(help="GT depth (as eval-depth), or a GT mesh / point cloud (.ply/.obj)")
    tau: float = option(1.0, "F-score distance threshold in mm")
    min_depth: float = _min_depth_option()
    max_depth: float = _max_depth_option()
    median_scaling: bool = _median_scaling_option()
    pred_kind: str = option("depth", PRED_KIND_HELP, cli=False)
    intrinsics: str | None = option(None, "K at the GT resolution", metavar="FILE",
                                    default_text="the sequence's K, else the SCARED normalised K")
    samples: int = option(DEFAULT_SURFACE_SAMPLES, "surface mode: samples per mesh")
    seed: int = option(0, "surface mode: sampling seed (pred; GT uses seed + 1)")
    # --crop-margin MM / --no-crop (None): recon.commands.eval_pointcloud
    crop_margin: float | None = option(DEFAULT_CROP_MARGIN_MM, "surface mode: crop the GT to the prediction's "
                                       "bounding box grown by this (mm); None: no crop", cli=False)
    stride: int = option(1, "depth mode: keep every STRIDE-th pixel of both clouds (K adjusted); 2-4 speeds up "
                         "full-resolution SCARED frames 4-16x; accuracy is biased up by the sparser GT cloud (about "
                         "the GT pixel spacing)")
    data_root: str | None = _data_root_option()
    undistort: bool = _undistort_option()
    progress: bool = _progress_option()


    @property
    def protocol(self) -> DepthProtocol:
        return DepthProtocol(self.min_depth, self.max_depth, self.median_scaling)


# --------------------------------------------------------------------------- loading
def _load_array(path: Path, keys: tuple[str, ...]) -> tuple[np.ndarray, np.ndarray | None]:
    """A .npy array (memory-mapped), or the first of ``keys`` in an .npz with its ``frames``
    entry (None if absent); ReconError if unreadable."""
    if path.is_file() and path.stat().st_size == 0:
        raise ReconError(f"{path}: empty file (0 bytes); pass the array file itself, written completely")
    try:
        if path.suffix == ".npz":
            with np.load(path, allow_pickle=False) as z:
                for k in keys:
                    if k in z.files:
                        frames = np.asarray(z["frames"]) if "frames" in z.files else None
                        return z[k], frames
                raise ReconError(f"{path}: no key {' or '.join(map(repr, keys))} in .npz (has {z.files}); "
                                 f"save the stack under key {keys[0]!r}")
        return np.load(path, mmap_mode="r", allow_pickle=False), None
    except ReconError:
        raise
    except Exception as exc:
        raise ReconError(f"{path}: cannot read array ({type(exc).__name__}: {exc}); re-export the file") from None


def _as_stack(a: np.ndarray, path: Path, what: str) -> np.ndarray:
    """(N, h, w) view of a depth stack given as (h, w), (N, h, w) or (N, 1, h, w)."""
    if a.ndim == 2:
        a = a[None]
    elif a.ndim == 4 and a.shape[1] == 1:
        a = a[:, 0]
    if a.ndim != 3 or min(a.shape) == 0:
        raise ReconError(f"{path}: {what} must be a stack (N, H, W), got shape {a.shape}")
    if not np.issubdtype(a.dtype, np.number):
        raise ReconError(f"{path}: {what} has non-numeric dtype {a.dtype}")
    return a


def _png_unit(folder: Path, first: Path | None = None) -> float:
    """Depth per PNG step of a `recon run` depth/ folder: its summary.json's ``units`` (0.01 mm,
    or 1e-4 relative units in relative scale mode); without a summary, the ``depth unit`` text
    chunk of its first PNG (``first``); else 0.01 mm."""

    try:
        return float(json.loads((folder.parent / "summary.json").read_text())["units"]["depth_png_unit"])
    except (OSError, ValueError, KeyError, TypeError):
        pass
    try:
        return float(png_text(first.read_bytes())["depth unit"].split()[0])
    except (AttributeError, OSError, ValueError, KeyError, IndexError):
        return MM.depth_png_unit


def _read_depth_pngs(folder: Path) -> np.ndarray:
    import cv2

    files = sorted(folder.glob("*.png"))
    if not files:
        raise ReconError(f"{folder}: no depth PNGs; pass a folder with depth.npz, depth.npy or depth/*.png")
    unit = _png_unit(folder, files[0])
    out = []
    for f in files:
        img = cv2.imread(str(f), cv2.IMREAD_UNCHANGED)
        if img is None or img.ndim != 2 or img.dtype != np.uint16:
            raise ReconError(f"{f}: not a 16-bit single-channel depth PNG; re-run `recon run`")
        out.append(img.astype(np.float32) * unit)
    return np.stack(out)


@dataclass
class PredictedDepth:
    """A prediction stack (N, h, w) of ``kind`` (indexable; array or memmap) and, when the file
    says so, the GT frame index of each entry (``frames`` (N,) int, e.g. a keyframe-only run)."""

    stack: object
    frames: np.ndarray | None
    source: str
    kind: str

    def __len__(self) -> int:
        return len(self.stack)


def _check_kind(kind: str) -> str:
    if kind not in M.PRED_KINDS:
        raise ReconError(f"prediction kind {kind!r}: expected one of {', '.join(M.PRED_KINDS)}")
    return kind


def load_pred_depth(path: str | Path, pred_kind: str = "depth") -> PredictedDepth:
    """Predicted depth / disparity stack from any supported input (see the module doc)."""
    path, kind = Path(path), _check_kind(pred_kind)
    frames = None
    if path.is_dir():
        if kind == "sigmoid":
            cand = path / "disp.npy"
            if not cand.is_file():
                raise ReconError(f"{path}: no disp.npy for --disp; pass a `recon predict` folder or drop --disp")
            stack = _as_stack(_load_array(cand, PRED_DEPTH_KEYS)[0], cand, "disparity")
        elif kind == "disparity":
            raise ReconError(f"{path}: --scaled-disp needs the reference's saved disparity file (.npy), not a folder")
        elif (path / "depth.npy").is_file():
            stack = _as_stack(_load_array(path / "depth.npy", PRED_DEPTH_KEYS)[0], path / "depth.npy", "depth")
        elif (path / "depth.npz").is_file():
            a, frames = _load_array(path / "depth.npz", PRED_DEPTH_KEYS)
            stack = _as_stack(a, path / "depth.npz", "depth")
        elif (path / "depth").is_dir():
            stack = _read_depth_pngs(path / "depth")
        else:
            raise ReconError(f"{path}: no depth.npy, depth.npz or depth/ in folder; pass a `recon predict`/`recon run` output")
    elif path.is_file():
        if path.suffix not in (".npy", ".npz"):
            mesh = "; a mesh / point cloud is evaluated by `recon eval-pointcloud`" if _is_surface_file(str(path)) else ""
            raise ReconError(f"{path}: unsupported prediction file; pass a .npy/.npz stack (N, H, W) or an output "
                             f"folder{mesh}")
        a, frames = _load_array(path, PRED_DEPTH_KEYS)
        stack = _as_stack(a, path, "prediction")
    else:
        raise ReconError(f"{path}: prediction not found")
    if frames is not None:
        frames = np.asarray(frames).ravel()
        if len(frames) != len(stack) or not np.issubdtype(frames.dtype, np.integer):
            raise ReconError(f"{path}: 'frames' must hold one integer frame index per prediction "
                             f"({len(stack)}), got {frames.shape} {frames.dtype}")
    return PredictedDepth(stack, frames, str(path), kind)


def _open_sequence(spec: str, data_root: str | None, undistort: bool = True):
    if Path(spec).suffix.lower() in (".npy", ".npz", ".txt", ".tum", ".kitti", *MESH_SUFFIXES):
        raise ReconError(f"{spec}: file not found")
    try:
        from recon.data import open_sequence
    except ImportError:
        raise ReconError(f"{spec}: reading sequences needs recon.data.open_sequence, which is not available "
                         "in this installation; pass a .npy/.npz stack instead") from None
    return open_sequence(spec, data_root, undistort=undistort)


@dataclass
class GroundTruthDepth:
    """GT depth frames (N, H, W) mm, indexable; ``K`` (3, 3) at the GT resolution when known."""
    frames: object  # array, memmap or _SeqDepth
    K: np.ndarray | None
    source: str

    def __len__(self) -> int:
        return len(self.frames)


class _SeqDepth:
    """GT depth of a sequence as an indexable stack."""
    def __init__(self, seq):
        self.seq = seq

    def __len__(self) -> int:
        return len(self.seq)

    def __getitem__(self, i: int) -> np.ndarray:
        return self.seq.gt_depth(i)


def refuse_non_gt(path: Path, what: str, formats: str) -> None:
    """ReconError for a ``--gt`` that cannot hold ground truth: a video, or a folder (or a file in
    one) that another recon command wrote (``recon.lock`` marker; ``recon synth`` trees hold GT)."""
    if path.is_file() and path.suffix.lower() in VIDEO_SUFFIXES:
        raise ReconError(f"--gt {path}: a video holds no {what} ground truth; pass {formats}")
    folder = path if path.is_dir() else path.parent
    marker = read_marker(folder)
    if marker is not None and marker[0] != "recon synth" and (folder == path or path.name in marker[1]):
        where = f"the output of {marker[0]}" if folder == path else f"in the output of {marker[0]}"
        raise ReconError(f"--gt {path}: {where} (estimates), not ground truth; pass {formats}")


def load_gt_depth(spec: str | Path, data_root: str | None = None, undistort: bool = True) -> GroundTruthDepth:
    """GT depth from a .npy stack, an .npz (key ``data`` or ``arr_0``) or a sequence spec / folder
    (``undistort``: as recon's predictions are made when the calibration has distortion; False:
    the raw maps, as the reference evaluates)."""
    path = Path(spec)
    refuse_non_gt(path, "depth", GT_FORMATS)
    if path.is_file():
        if path.suffix not in (".npy", ".npz"):
            raise ReconError(f"--gt {path}: unsupported GT file ({path.suffix or 'no suffix'}); pass {GT_FORMATS}")
        return GroundTruthDepth(_as_stack(_load_array(path, GT_DEPTH_KEYS)[0], path, "GT depth"), None, str(path))
    seq = _open_sequence(str(spec), data_root, undistort)
    if not seq.has_depth:
        raise ReconError(f"{spec}: sequence has no GT depth; evaluate on a sequence with ground truth")
    return GroundTruthDepth(_SeqDepth(seq), seq.intrinsics.K, str(spec))


def _pairs(pred: PredictedDepth, gt: GroundTruthDepth, progress: bool = True) -> Iterator[tuple[int, np.ndarray, np.ndarray]]:
    """``(GT frame index, pred (h, w), gt (H, W) mm)`` for every prediction, in order."""
    if pred.frames is None:
        if len(pred) != len(gt):
            raise ReconError(f"{pred.source} has {len(pred)} frames but GT {gt.source} has {len(gt)}; pass predictions "
                             "for exactly the GT frames, in order (or an .npz with their indices under 'frames')")
        index = np.arange(len(gt))
    else:
        index = pred.frames
        bad = index[(index < 0) | (index >= len(gt))]
        if len(bad):
            raise ReconError(f"{pred.source}: frame index {int(bad[0])} is outside GT {gt.source} (0..{len(gt) - 1}); "
                             "evaluate against the sequence the prediction was made from")
    for j in progress_bar(range(len(index)), enabled=progress, desc="eval", unit="frame", leave=False):
        i = int(index[j])
        yield i, np.asarray(pred.stack[j], dtype=np.float64), np.asarray(gt.frames[i], dtype=np.float64)


# --------------------------------------------------------------------------- depth
def _evaluate_depth_stack(pred: PredictedDepth, gt: GroundTruthDepth, protocol: DepthProtocol, label: str,
                          progress: bool = True) -> DepthEvaluator:
    ev = DepthEvaluator(protocol, pred.kind, label)
    for i, p, g in _pairs(pred, gt, progress):
        ev.add(i, p, g)
    if not ev.n_frames:
        raise _nothing_evaluated(ev.warnings, ev.n_added, pred.source, gt.source, protocol)
    return ev


def _nothing_evaluated(warnings: list[dict], n: int, pred: str, gt: str, protocol: DepthProtocol) -> ReconError:
    """The one-line error when none of the ``n`` paired frames could be evaluated, naming the file
    at fault: the GT when no frame has a valid GT pixel, else the prediction."""
    lo, hi = protocol.min_depth, protocol.max_depth
    kinds = {w["kind"] for w in warnings} - {"nonfinite_pred"}
    if kinds == {"no_valid_gt"}:
        return ReconError(f"--gt {gt}: no valid GT pixel in any of its {n} paired frames (valid: depth in ({lo:g}, "
                          f"{hi:g}) mm; 0 / NaN = unknown); check that it holds depth in mm, or --min-depth / --max-depth")
    first = next((w["message"] for w in warnings if w["kind"] != "nonfinite_pred"), None)
    return ReconError(f"--pred {pred}: none of its {n} frames could be evaluated against {gt}"
                      + (f" (first: {first})" if first else "") + "; check that it holds depth (or pass --disp / "
                      "--scaled-disp) and the prediction covers the GT")


def evaluate_depth(cfg: DepthEvalConfig) -> dict:
    """Table 2's depth evaluation (``recon.evaluation.DepthEvaluator``). Returns a dict with
    exactly ``DEPTH_JSON_KEYS``:

    each of ``abs_rel sq_rel rmse rmse_log a1 a2 a3``: ``{"mean": m, "ci95": [lo, hi]}`` over the
    evaluated frames; ``n_frames`` (evaluated), ``n_frames_total`` (predicted frames paired with
    GT), ``n_frames_excluded``; ``per_frame``: list of ``{frame (GT index), <metrics>, scale,
    n_valid, n_excluded, n_nonfinite}``; ``warnings``: list of ``{frame, kind, count, message}``
    with kind ``nonfinite_pred`` (count = NaN/inf pixels of the input), ``no_valid_gt`` or
    ``no_valid_pred`` (frame excluded); ``protocol``: ``{min_depth, max_depth, median_scaling,
    pred_kind}``; ``compare``: null, or ``{"pred", "n_frames", "metrics": {m: {"mean", "ci95",
    "mean_diff", "t_test_p", "wilcoxon_p"}}}`` for the second prediction on the frames valid in
    both (mean_diff = pred - compare); ``settings``: the config.
    """
    protocol = cfg.protocol
    gt = load_gt_depth(cfg.gt, cfg.data_root, cfg.undistort)
    ev = _evaluate_depth_stack(load_pred_depth(cfg.pred, cfg.pred_kind), gt, protocol, "pred", cfg.progress)
    result = {**ev.result().to_dict(), "compare": None, "settings": asdict(cfg)}
    if cfg.compare:
        ev2 = _evaluate_depth_stack(load_pred_depth(cfg.compare, cfg.pred_kind), gt, protocol, "compare", cfg.progress)
        result["warnings"] += ev2.warnings
        result["compare"] = _compare(result["per_frame"], [r.to_dict() for r in ev2.rows], M.DEPTH_METRICS, cfg.compare)
    return result


def _compare(rows_a: list[dict], rows_b: list[dict], keys, label: str) -> dict:
    by_b = {r["frame"]: r for r in rows_b}
    common = [r for r in rows_a if r["frame"] in by_b]
    if not common:
        raise ReconError(f"{label}: no frame is valid in both predictions; nothing to compare")
    out = {}
    for k in keys:
        a = np.array([r[k] for r in common])
        b = np.array([by_b[r["frame"]][k] for r in common])
        out[k] = {"mean": float(b.mean()), "ci95": list(ci95(b)), **paired_tests(a, b)}
    return {"pred": str(label), "n_frames": len(common), "metrics": out}


# --------------------------------------------------------------------------- point clouds
def _is_surface_file(path: str) -> bool:
    return Path(path).suffix.lower() in MESH_SUFFIXES


def evaluate_pointcloud(cfg: PointCloudEvalConfig) -> dict:
    """Table 9's point-cloud evaluation from depth, or surface distances between meshes / clouds.

    Depth mode: exactly ``POINTCLOUD_JSON_KEYS``: ``mode`` = "depth"; each of ``accuracy sq_rel
    rmse_log completeness chamfer fscore`` as ``{"mean", "ci95"}`` (see
    ``recon.metrics.pointcloud_frame_metrics``; mm, fscore at ``tau``); ``n_frames``,
    ``n_frames_total``, ``n_frames_excluded``, ``per_frame`` (``{frame, <metrics>, scale, n_valid,
    n_excluded, n_nonfinite}``), ``warnings`` (as eval-depth), ``protocol``, ``settings`` (config
    + the K used). Surface mode (either input a .ply/.obj/... file): exactly ``MESH_JSON_KEYS``:
    ``mode`` = "mesh" and ``recon.evaluation.SurfaceEvalResult.to_dict()`` (``accuracy
    completeness chamfer precision recall fscore``, ``tau``, point counts, ``pred_kind`` /
    ``gt_kind`` "mesh" | "cloud", ``crop_margin``, ``n_samples``, ``seed``), ``settings``.
    """

    V.positive("--tau", cfg.tau, required=True, unit="mm")
    V.at_least("--samples", cfg.samples, 1)
    V.at_least("--stride", cfg.stride, 1)
    V.non_negative("--crop-margin", cfg.crop_margin)
    if _is_surface_file(cfg.pred) or _is_surface_file(cfg.gt):
        if not (_is_surface_file(cfg.pred) and _is_surface_file(cfg.gt)):
            flag, other = ("--pred", cfg.pred) if not _is_surface_file(cfg.pred) else ("--gt", cfg.gt)
            inside = [Path(other) / n for n in ("mesh.ply", "points.ply", "gt_mesh.ply") if (Path(other) / n).is_file()]
            hint = f" such as {inside[0]}" if inside else ""
            raise ReconError(f"{flag} {other}: surface mode (the other input is a mesh / point cloud) needs a mesh or "
                             f"point cloud file ({', '.join(MESH_SUFFIXES)}) here too{hint}")
        r = surface_metrics(cfg.pred, cfg.gt, tau=cfg.tau, n_samples=cfg.samples, seed=cfg.seed,
                            crop_margin=cfg.crop_margin)
        return {"mode": "mesh", **r.to_dict(), "settings": asdict(cfg)}

    protocol = cfg.protocol
    gt = load_gt_depth(cfg.gt, cfg.data_root, cfg.undistort)
    pred = load_pred_depth(cfg.pred, cfg.pred_kind)
    H, W = np.asarray(gt.frames[0]).shape
    if cfg.intrinsics:
        from recon.data.folder import read_intrinsics_file

        K = read_intrinsics_file(Path(cfg.intrinsics), W, H).K
    elif gt.K is not None:
        K = gt.K
    else:
        from recon.data.types import Intrinsics

        K = Intrinsics.scared_normalised(W, H).K
    ev = DepthEvaluator(protocol, pred.kind, "pred")
    rows = []
    for i, p, g in _pairs(pred, gt, cfg.progress):
        if g.shape != (H, W):
            raise ReconError(f"{cfg.gt}: GT frame {i} is {g.shape[1]}x{g.shape[0]}, frame 0 is {W}x{H}; "
                             "all GT frames must share one resolution")
        f = ev.prepare(i, p, g)
        if f is None:
            continue
        f, gs, Ks = M.subsample_frame(f, g, K, cfg.stride)
        if f.problem:
            ev.warnings.append({"frame": i, "kind": "no_valid_pred", "count": 1,
                                "message": f"pred frame {i}: {f.problem}; frame excluded"})
            continue
        m = M.pointcloud_frame_metrics(f, gs, Ks, cfg.tau)
        rows.append({"frame": i, **m, "scale": f.scale, "n_valid": f.n_valid, "n_excluded": f.n_excluded,
                     "n_nonfinite": f.n_nonfinite_input})
    if not rows:
        raise _nothing_evaluated(ev.warnings, ev.n_added, pred.source, gt.source, protocol)
    summary = {k: {"mean": float(np.mean([r[k] for r in rows])), "ci95": list(ci95([r[k] for r in rows]))}
               for k in M.POINTCLOUD_METRICS}
    return {"mode": "depth", **summary, "n_frames": len(rows), "n_frames_total": ev.n_added,
            "n_frames_excluded": ev.n_added - len(rows), "per_frame": rows, "warnings": ev.warnings,
            "protocol": {**asdict(protocol), "pred_kind": pred.kind}, "units": dict(POINTCLOUD_UNITS),
            "settings": {**asdict(cfg), "K": K.tolist()}}


# --------------------------------------------------------------------------- pose
@dataclass
class _LoadedTrajectory:
    traj: Trajectory
    file_clock: bool  # timestamps came from the file (not a sequence's frame-rate clock)


def load_trajectory(spec: str | Path, relative: bool = False, data_root: str | None = None,
                    fps: float | None = None) -> _LoadedTrajectory:
    """Camera-to-world poses (N, 4, 4) mm from any supported trajectory input (see module doc),
    with timestamps in seconds where known."""
    path = Path(spec)
    if path.is_dir():
        if (path / "trajectory.txt").is_file():
            path = path / "trajectory.txt"
        elif (path / "poses.npy").is_file():
            path, relative = path / "poses.npy", True
        else:
            return _sequence_trajectory(str(spec), data_root, fps, "folder has no trajectory.txt, poses.npy or GT poses")
    elif not path.is_file():
        return _sequence_trajectory(str(spec), data_root, fps, "sequence has no GT poses")
    t = read_trajectory(path, relative)
    return _LoadedTrajectory(t, t.timestamps is not None)


def _sequence_trajectory(spec: str, data_root: str | None, fps: float | None, why: str) -> _LoadedTrajectory:
    seq = _open_sequence(spec, data_root)
    if not seq.has_poses:
        raise ReconError(f"{spec}: {why}")
    T = check_poses(seq.poses(), spec)
    # the sequence's clock, as `recon run` and export-gt time its frames
    return _LoadedTrajectory(Trajectory(T, sequence_timestamps(seq, fps=fps)[0], spec), False)


def pair_trajectories(pred: _LoadedTrajectory, gt: _LoadedTrajectory, max_diff: float) -> tuple[np.ndarray, np.ndarray, dict]:
    """Pair predicted and GT poses (see the module doc). Returns ``(pred (M, 4, 4), gt (M, 4, 4),
    association {"method": "timestamps" | "index", "t_max_diff", "n_pred", "n_gt", "n_matched"})``."""
    p, g = pred.traj, gt.traj
    info = {"method": "index", "t_max_diff": None, "n_pred": len(p), "n_gt": len(g), "n_matched": min(len(p), len(g))}
    have_ts = p.timestamps is not None and g.timestamps is not None
    if have_ts and ((pred.file_clock and gt.file_clock) or len(p) != len(g)):
        if not max_diff >= 0:
            raise ReconError(f"--t-max-diff {max_diff}: must be >= 0 seconds")
        ip, ig = associate(p.timestamps, g.timestamps, max_diff)
        info.update(method="timestamps", t_max_diff=float(max_diff), n_matched=len(ip))
        if len(ip) < 3:
            raise ReconError(f"{p.source}: only {len(ip)} of its {len(p)} poses match a GT timestamp of {g.source} within "
                             f"{max_diff} s; both must be in seconds on one clock (TUM), or raise --t-max-diff")
        return p.T_world_cam[ip], g.T_world_cam[ig], info
    if len(p) != len(g):
        raise ReconError(f"{p.source}: {len(p)} poses but GT {g.source} has {len(g)}, and without timestamps on both "
                         "they cannot be associated; pass TUM files with timestamps (relative exports have one "
                         "entry fewer: use --relative/--gt-relative)")
    return p.T_world_cam, g.T_world_cam, info


MIN_ASSOCIATED = 0.9  # share of the predicted poses an evaluation must pair with GT (else refused)


def check_association(info: dict, pred: str, gt: str, allow_subset: bool) -> None:
    """ReconError naming both files and the counts when fewer than ``MIN_ASSOCIATED`` of the
    predicted poses found a GT pose (a clock or frame-rate mismatch would evaluate a silent
    subset), unless ``allow_subset``. A prediction of a subset of the GT's frames (keyframes, a
    stride) pairs all its poses and passes."""
    if allow_subset or info["n_matched"] >= MIN_ASSOCIATED * info["n_pred"]:
        return
    raise ReconError(f"{pred} ({info['n_pred']} poses) and {gt} ({info['n_gt']} poses): only {info['n_matched']} "
                     f"associated ({info['method']}); check that both use one clock (the same fps), or pass "
                     "--allow-subset to evaluate the associated poses alone")


def evaluate_pose(cfg: PoseEvalConfig) -> dict:
    """Ego-motion evaluation (``recon.evaluation.pose_metrics``). Returns exactly ``POSE_JSON_KEYS``:
    the fields of ``PoseEvalResult`` (``ate_sim3``, ``sim3_scale``, ``ate_snippet`` (+ ``_std``,
    ``_ci95``), ``re_snippet`` (radians, + ``_std``, ``_ci95``), ``ate_window_rmse``,
    ``rpe_trans``, ``rpe_rot``, ``n_poses``, ``n_snippets``, ``track_length``, ``per_snippet``:
    ``[{start, n_positions, ate, re, scale}]``), ``association`` (see ``pair_trajectories``),
    ``plot`` (the PNG path or null) and ``settings`` (the config).
    """

    if cfg.snippet is not None:
        V.at_least("--snippet", cfg.snippet, 2)
    V.positive("--t-max-diff", cfg.t_max_diff, unit="s")
    if cfg.fps is not None:
        V.positive("--fps", cfg.fps)
    if cfg.plot:
        V.writable_file("--plot", cfg.plot, (".png", ".jpg", ".jpeg"), example="trajectory.png")
    pred = load_trajectory(cfg.pred, cfg.relative, cfg.data_root, cfg.fps)
    refuse_non_gt(Path(cfg.gt), "pose", POSE_GT_FORMATS)
    gt = load_trajectory(cfg.gt, cfg.gt_relative, cfg.data_root, cfg.fps)
    P, G, info = pair_trajectories(pred, gt, cfg.t_max_diff)
    if len(G) < 3:
        raise ReconError(f"{cfg.gt}: {len(G)} poses; the pose evaluation needs at least 3")
    check_association(info, cfg.pred, cfg.gt, cfg.allow_subset)
    if cfg.snippet is not None and cfg.snippet > len(G):  # the default's windows shorten, as the reference's do
        raise ReconError(f"--snippet {cfg.snippet}: longer than the {len(G)} associated poses; use --snippet "
                         f"{min(SNIPPET_TRACK_LENGTH, len(G))} or longer trajectories")
    res = pose_metrics(P, G, cfg.snippet or SNIPPET_TRACK_LENGTH)
    plot = None
    if cfg.plot:
        from recon.io import write_atomic

        aligned, _ = M.align_sim3(P, G)
        img = draw_trajectories(G[:, :3, 3], aligned[:, :3, 3])
        write_atomic(cfg.plot, lambda p: write_png(p, img))
        plot = str(cfg.plot)
    return {**res.to_dict(), "association": info, "plot": plot, "settings": asdict(cfg)}


# --------------------------------------------------------------------------- export
def _gt_depth(seq, i: int) -> np.ndarray:
    """(H, W) float32 mm GT depth of position ``i`` at the native resolution, 0 where unknown."""
    return np.nan_to_num(np.asarray(seq.gt_depth(i), dtype=np.float32), nan=0.0, posinf=0.0, neginf=0.0)


def _stack_depths(depths: list[np.ndarray], what: str) -> np.ndarray:
    if len({d.shape for d in depths}) != 1:
        raise ReconError(f"{what}: GT depth frames differ in size; cannot stack them (export one keyframe size at a time)")
    return np.stack(depths)


def _skipped_motions_notice(skipped: list[dict], total: int, why: str) -> list[str]:
    if not skipped:
        return []
    s = skipped[0]
    return [f"{len(skipped)} of {total} GT motions skipped ({why}), e.g. {s['from']} -> {s['to']}; no motion "
            "spans more than one frame"]


def _export_sequence(sequence: str, data_root, poses: bool, fps: float | None, progress: bool, undistort: bool = True) -> dict:
    """Depth stack, motions between consecutive frame numbers and the TUM poses of a sequence."""
    seq = _open_sequence(sequence, data_root, undistort)
    if not seq.has_depth:
        raise ReconError(f"{sequence}: sequence has no GT depth to export")
    if poses and not seq.has_poses:
        raise ReconError(f"{sequence}: sequence has no GT poses; drop --poses")
    bar = progress_bar(range(len(seq)), enabled=progress, desc="export GT", unit="frame", leave=False)
    out = {"depth": _stack_depths([_gt_depth(seq, i) for i in bar], sequence), "lines": None, "notices": []}
    if poses:
        T = check_poses(seq.poses(), sequence)
        ids = seq.frame_ids
        keep = seq.one_frame_pairs()  # pairs by frame number
        skipped = [{"from": a, "to": b} for a, b in seq.gaps()]
        out.update(motions=motions_from_trajectory(T)[keep],
                   motion_frames=np.array([[ids[k], ids[k + 1]] for k in keep], np.int64).reshape(-1, 2),
                   skipped=skipped, T=T, timestamps=sequence_timestamps(seq, fps=fps)[0],
                   notices=_skipped_motions_notice(skipped, len(ids) - 1, "a frame is missing between them"))
    return out


def _export_split(split: str, data_root, poses: bool, progress: bool, undistort: bool = True) -> dict:
    """Depth of each split line in order; motions between consecutive lines that are consecutive
    frames of one keyframe (``recon.data.scared.open_split`` resolves the lines)."""

    samples = open_split(split, data_root)
    for s in samples:
        s.seq.undistort = undistort
        e = s.entry
        if not s.seq.has_depth:
            raise ReconError(f"{split}:{e.line_no}: {s.seq.root}: {e.folder} ({e.side}) has no GT depth (SCARED GT is "
                             "the left camera's, side l); fix the line")
        if poses and not s.seq.has_poses:
            raise ReconError(f"{split}:{e.line_no}: {s.seq.root}: {e.folder} ({e.side}) has no GT poses; drop --poses")
    bar = progress_bar(samples, enabled=progress, desc="export GT", unit="line", leave=False)
    out = {"depth": _stack_depths([_gt_depth(s.seq, s.position) for s in bar], split), "lines": len(samples),
           "notices": []}
    if poses:
        motions, frames, lines, skipped = [], [], [], []
        for a, b in zip(samples, samples[1:]):
            ea, eb = a.entry, b.entry
            if b.seq is a.seq and eb.frame_id == ea.frame_id + 1:
                T = np.stack([x.seq.frame(x.position, with_depth=False).T_world_cam for x in (a, b)])
                motions.append(motions_from_trajectory(check_poses(T, split))[0])
                frames.append([ea.frame_id, eb.frame_id])
                lines.append([ea.line_no, eb.line_no])
            else:
                skipped.append({"from": f"line {ea.line_no}", "to": f"line {eb.line_no}"})
        if not motions:
            raise ReconError(f"{split}: no two consecutive lines are consecutive frames of one keyframe, so there is "
                             "no GT motion to export; drop --poses (or export a sequence with --sequence --poses)")
        out.update(motions=np.stack(motions), motion_frames=np.array(frames, np.int64),
                   motion_lines=np.array(lines, np.int64), skipped=skipped,
                   notices=_skipped_motions_notice(skipped, len(samples) - 1,
                                                   "consecutive lines that are not consecutive frames of one keyframe"))
    return out


def export_gt(sequence: str | None, out: str | Path, poses: bool = False, fps: float | None = None,
              data_root: str | None = None, progress: bool = True, split: str | None = None,
              undistort: bool = True) -> dict:
    """Write GT in the reference's layout: of a ``sequence``, or of exactly the lines of a ``split`` file.

    ``out`` (.npz): key ``data`` = GT depth (N, H, W) float32 mm at the native resolution, 0
    where unknown (the reference's ``gt_depths.npz``): every frame of the sequence, or one
    entry per split line in the file's order. With ``poses``: ``<out stem>_poses.npz`` with key
    ``data`` = relative GT poses (M, 4, 4) float64, each ``inv(T_b) @ T_a`` for camera-to-world
    poses of frames a -> b = a + 1, i.e. it maps camera-a points into camera b (the reference's
    ``gt_poses_*.npz``; the direction of ``recon predict``'s ``poses.npy``; evaluate with ``recon
    eval-pose --gt-relative``), and key ``frames`` (M, 2) int64, the frame numbers (a, b). Frames
    are paired by number: a motion across a missing frame (sequence) or between consecutive
    split lines that are not consecutive frames of one keyframe is skipped and reported in
    ``notices``, never exported as a two-frame motion; split exports also hold ``lines`` (M, 2),
    the 1-based line numbers of each motion. A sequence export also writes ``<out
    stem>_trajectory.txt``, its camera-to-world poses as TUM (metres; frame number f at
    (f - first) / fps seconds) for evo; a split export writes none (its lines may come from
    several keyframes, each with its own world frame).

    ``undistort``: GT depth undistorted when the calibration has distortion coefficients, as recon
    undistorts its inputs; False writes the raw maps, as the reference's export scripts do.

    ``out`` ending in ``.txt`` writes only the sequence's camera-to-world GT poses as TUM (as
    above; ``poses`` is implied, no depth is read); another extension is a ReconError.

    Everything is computed before anything is written. A split line naming a missing folder or
    frame is a ReconError naming the line. Returns ``{"depth": path, "poses": path or None,
    "trajectory": path or None, "frames": N, "size": [W, H], "lines": N or None, "motions": M or
    None, "skipped_motions": [{"from", "to"}], "notices": [str]}``.
    """

    if (sequence is None) == (split is None):
        raise ReconError("export-gt: pass exactly one of --sequence SPEC and --split FILE")
    out = writable_file("--out", out, (".npz", ".txt"), example="gt_depths.npz")  # before anything is read
    if out.suffix.lower() == ".txt":  # the GT trajectory as TUM; .npz: GT depth in the reference's layout
        return _export_tum(sequence, split, out, fps, data_root)
    r = _export_sequence(sequence, data_root, poses, fps, progress, undistort) if split is None else \
        _export_split(split, data_root, poses, progress, undistort)
    pose_path = tum_path = None
    if poses:
        pose_path = out.with_name(out.stem + "_poses.npz")
        extra = {"lines": r["motion_lines"]} if "motion_lines" in r else {}
        save_npz_atomic(pose_path, data=r["motions"], frames=r["motion_frames"], **extra)
        if "T" in r:
            tum_path = out.with_name(out.stem + "_trajectory.txt")
            write_tum(tum_path, r["T"], r["timestamps"])
    save_npz_atomic(out, data=r["depth"])
    N, H, W = r["depth"].shape
    return {"depth": str(out), "poses": str(pose_path) if pose_path else None,
            "trajectory": str(tum_path) if tum_path else None, "frames": N, "size": [W, H], "lines": r["lines"],
            "motions": int(len(r["motions"])) if poses else None, "skipped_motions": r.get("skipped", []),
            "notices": r["notices"]}


def _export_tum(sequence: str | None, split: str | None, out: Path, fps: float | None, data_root) -> dict:
    """``export_gt`` to a ``.txt``: the sequence's GT trajectory as TUM (metres, seconds)."""
    if sequence is None:
        raise ReconError(f"{out}: a TUM trajectory needs --sequence (the lines of --split {split} may come from "
                         "several keyframes, each with its own world frame); export a split to an .npz")
    seq = _open_sequence(sequence, data_root)
    if not seq.has_poses:
        raise ReconError(f"{sequence}: sequence has no GT poses to write to {out}; pass an .npz for its GT depth")
    T = check_poses(seq.poses(), sequence)
    write_tum(out, T, sequence_timestamps(seq, fps=fps)[0])
    return {"depth": None, "poses": None, "trajectory": str(out), "frames": len(T), "size": None, "lines": None,
            "motions": None, "skipped_motions": [], "notices": []}


# --------------------------------------------------------------------------- text output
def markdown_table(result: dict, keys, title: str = "") -> str:
    """Markdown table of ``{"mean", "ci95"}`` entries with their unit (``result["units"]``) and the
    compare block if present."""
    head = "| metric | unit | mean | 95% CI |" + (" compare mean | t-test p | Wilcoxon p |" if result.get("compare") else "")
    sep = "|---|---|---|---|" + ("---|---|---|" if result.get("compare") else "")
    lines = ([f"### {title}", ""] if title else []) + [head, sep]
    units = result.get("units", {})
    for k in keys:
        v = result[k]
        line = f"| {k} | {units.get(k, '')} | {v['mean']:.4f} | [{v['ci95'][0]:.4f}, {v['ci95'][1]:.4f}] |"
        if result.get("compare"):
            c = result["compare"]["metrics"][k]
            line += f" {c['mean']:.4f} | {c['t_test_p']:.3g} | {c['wilcoxon_p']:.3g} |"
        lines.append(line)
    return "\n".join(lines)
