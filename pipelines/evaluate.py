"""Evaluation pipelines behind ``recon eval-depth``, ``eval-pose``, ``eval-pointcloud`` and
``export-gt``: load predictions and ground truth from the formats users hold, apply the paper's
protocols (``recon.metrics``), summarise per-frame values (``recon.stats``) and return plain
JSON-serialisable dicts. Writing files is left to the caller (the CLI writes them atomically).

Inputs
------
Predicted depth ``pred``: a ``.npy`` stack (N, h, w) (or (N, 1, h, w)) of depth, or of sigmoid
disparity with ``disp=True`` (converted with ``recon.geometry.disp_to_depth``, min 0.1 / max
150); a ``recon predict`` output folder (``depth.npy``, or ``disp.npy`` with ``disp=True``); a
``recon run`` output folder (``depth.npz`` key ``depth``, else ``depth/*.png`` 16-bit in units
of 0.01 mm, sorted by name).

GT depth ``gt``: a ``.npy`` stack (N, H, W) mm, an ``.npz`` with key ``data`` (the reference's
``gt_depths.npz``, also what ``export_gt`` writes), or a sequence spec / folder opened with
``recon.data.open_sequence`` (``scared/d1k1``, ``synthetic/<name>``, a path).

Trajectories: TUM files (``recon.trajectory.read_tum``), ``.npy`` / ``.npz`` (key ``data``)
(N, 4, 4) camera-to-world, or relative motions (N-1, 4, 4) where entry i maps camera-i points
into camera i+1 (``recon predict``'s ``poses.npy`` for pred with ``relative``; the reference's /
``export_gt``'s GT pose exports with ``gt_relative``), ``recon run`` folders (``trajectory.txt``),
``recon predict`` folders (``poses.npy``, always relative), or a sequence with GT poses.

Outputs: see ``DEPTH_JSON_KEYS``, ``POSE_JSON_KEYS``, ``POINTCLOUD_JSON_KEYS`` and
``MESH_JSON_KEYS`` (documented again in each command's ``--help``).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable, Iterator

import numpy as np

from recon import metrics as M
from recon.errors import ReconError
from recon.stats import ci95, paired_tests, summarize

DEPTH_PNG_UNIT_MM = 0.01  # `recon run` writes depth/ PNGs as uint16 in 0.01 mm

DEPTH_JSON_KEYS = (*M.DEPTH_METRICS, "n_frames", "n_frames_total", "n_frames_excluded", "per_frame",
                   "warnings", "compare", "settings")
DEPTH_PER_FRAME_KEYS = ("frame", *M.DEPTH_METRICS, "scale", "n_valid", "n_excluded", "n_nonfinite")
POSE_JSON_KEYS = ("ate_snippet", "ate_snippet_sfmlearner", "re_snippet", "ate_sim3", "sim3_scale", "rpe_trans",
                  "rpe_rot", "n_frames", "n_snippets", "per_snippet", "plot", "settings")
POSE_PER_SNIPPET_KEYS = ("start", "ate", "ate_sfmlearner", "re", "scale")
POINTCLOUD_JSON_KEYS = ("mode", *M.POINTCLOUD_METRICS, "n_frames", "n_frames_total", "n_frames_excluded",
                        "per_frame", "warnings", "settings")
POINTCLOUD_PER_FRAME_KEYS = ("frame", *M.POINTCLOUD_METRICS, "scale", "n_valid", "n_excluded", "n_nonfinite")
MESH_JSON_KEYS = ("mode", *M.CLOUD_METRICS, "n_pred_points", "n_gt_points", "settings")


# --------------------------------------------------------------------------- configs
@dataclass
class DepthEvalConfig:
    pred: str  # prediction: .npy stack, `recon predict` or `recon run` folder
    gt: str  # GT: .npy stack, .npz (key data) or sequence spec / folder
    min_depth: float = 1e-3  # GT valid above this (mm); predictions clamped to it
    max_depth: float = 150.0  # GT valid below this (mm); 150 SCARED/Hamlyn, 180 SERV-CT
    median_scaling: bool = True  # per-frame median(gt)/median(pred) scale
    disp: bool = False  # pred holds sigmoid disparity, converted with disp_to_depth
    compare: str | None = None  # a second prediction for paired tests
    data_root: str | None = None  # root for sequence specs


@dataclass
class PoseEvalConfig:
    pred: str  # predicted trajectory
    gt: str  # GT trajectory or sequence spec
    snippet: int = 5  # snippet length of the SfMLearner ATE
    relative: bool = False  # pred is relative motions (recon predict's poses.npy)
    gt_relative: bool = False  # GT array is relative motions (the reference's / export-gt's pose export)
    plot: str | None = None  # write a PNG of the aligned trajectories here
    data_root: str | None = None


@dataclass
class PointCloudEvalConfig:
    pred: str  # depth prediction (as DepthEvalConfig.pred) or a mesh (.ply/.obj/.off/.stl)
    gt: str  # GT depth (as DepthEvalConfig.gt) or a mesh
    tau: float = 1.0  # F-score threshold, mm
    min_depth: float = 1e-3
    max_depth: float = 150.0
    median_scaling: bool = True
    disp: bool = False
    intrinsics: str | None = None  # K file; default: the sequence's K, else the SCARED normalised K
    samples: int = 200000  # mesh mode: surface samples per mesh
    seed: int = 0  # mesh mode: sampling seed
    crop_to_pred_bbox: bool = False  # mesh mode: drop GT samples outside the prediction's bbox
    stride: int = 1  # depth mode: use every stride-th pixel (both clouds) for speed; 1 = all
    data_root: str | None = None


MESH_SUFFIXES = (".ply", ".obj", ".off", ".stl", ".glb")


# --------------------------------------------------------------------------- loading
def _load_array(path: Path, keys: tuple[str, ...] = ("data",)) -> np.ndarray:
    """A .npy array (memory-mapped) or the first of ``keys`` in an .npz; ReconError if unreadable."""
    try:
        if path.suffix == ".npz":
            with np.load(path, allow_pickle=False) as z:
                for k in keys:
                    if k in z.files:
                        return z[k]
                raise ReconError(f"{path}: no key {' or '.join(map(repr, keys))} in .npz (has {z.files}); "
                                 f"save the stack under key {keys[0]!r}")
        return np.load(path, mmap_mode="r", allow_pickle=False)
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


def _read_depth_pngs(folder: Path) -> np.ndarray:
    import cv2

    files = sorted(folder.glob("*.png"))
    if not files:
        raise ReconError(f"{folder}: no depth PNGs; pass a folder with depth.npz, depth.npy or depth/*.png")
    out = []
    for f in files:
        img = cv2.imread(str(f), cv2.IMREAD_UNCHANGED)
        if img is None or img.ndim != 2 or img.dtype != np.uint16:
            raise ReconError(f"{f}: not a 16-bit single-channel depth PNG; re-run `recon run`")
        out.append(img.astype(np.float32) * DEPTH_PNG_UNIT_MM)
    return np.stack(out)


def load_pred_depth(path: str | Path, disp: bool = False) -> np.ndarray:
    """Predicted depth stack (N, h, w) (float array or memmap) from any supported input."""
    path = Path(path)
    if path.is_dir():
        if disp:
            cand = path / "disp.npy"
            if not cand.is_file():
                raise ReconError(f"{path}: no disp.npy for --disp; pass a `recon predict` folder or drop --disp")
            stack = _as_stack(_load_array(cand), cand, "disparity")
        elif (path / "depth.npy").is_file():
            stack = _as_stack(_load_array(path / "depth.npy"), path / "depth.npy", "depth")
        elif (path / "depth.npz").is_file():
            stack = _as_stack(_load_array(path / "depth.npz", ("depth", "data")), path / "depth.npz", "depth")
        elif (path / "depth").is_dir():
            return _read_depth_pngs(path / "depth")
        else:
            raise ReconError(f"{path}: no depth.npy, depth.npz or depth/ in folder; pass a `recon predict`/`recon run` output")
    elif path.is_file():
        if path.suffix not in (".npy", ".npz"):
            raise ReconError(f"{path}: unsupported prediction file; pass a .npy stack (N, H, W) or an output folder")
        stack = _as_stack(_load_array(path, ("depth", "disp", "data")), path, "prediction")
    else:
        raise ReconError(f"{path}: prediction not found")
    if disp:
        from recon.geometry import disp_to_depth

        return _LazyMap(stack, lambda d: disp_to_depth(np.asarray(d, dtype=np.float64))[1])
    return stack


class _LazyMap:
    """Frames of ``base`` transformed on access (keeps memory flat for long stacks)."""

    def __init__(self, base, fn: Callable[[np.ndarray], np.ndarray]):
        self.base, self.fn = base, fn

    def __len__(self) -> int:
        return len(self.base)

    def __getitem__(self, i: int) -> np.ndarray:
        return self.fn(self.base[i])


def _open_sequence(spec: str, data_root: str | None):
    if Path(spec).suffix.lower() in (".npy", ".npz", ".txt", ".tum", *MESH_SUFFIXES):
        raise ReconError(f"{spec}: file not found")
    try:
        from recon.data import open_sequence
    except ImportError:
        raise ReconError(f"{spec}: reading sequences needs recon.data.open_sequence, which is not available "
                         "in this installation; pass a .npy/.npz stack instead") from None
    return open_sequence(spec, data_root)


@dataclass
class GroundTruthDepth:
    """GT depth frames (N, H, W) mm, indexable; ``K`` (3, 3) at the GT resolution when known."""

    frames: object  # array, memmap or _LazyMap
    K: np.ndarray | None
    source: str

    def __len__(self) -> int:
        return len(self.frames)


def load_gt_depth(spec: str | Path, data_root: str | None = None) -> GroundTruthDepth:
    """GT depth from a .npy stack, an .npz (key ``data``) or a sequence spec / folder."""
    path = Path(spec)
    if path.is_file():
        if path.suffix not in (".npy", ".npz"):
            raise ReconError(f"{path}: unsupported GT file; pass a .npy stack, an .npz with key 'data' or a sequence")
        return GroundTruthDepth(_as_stack(_load_array(path, ("data",)), path, "GT depth"), None, str(path))
    seq = _open_sequence(str(spec), data_root)
    if not seq.has_depth:
        raise ReconError(f"{spec}: sequence has no GT depth; evaluate on a sequence with ground truth")
    intr = seq.intrinsics
    return GroundTruthDepth(_LazyMap(_SeqIndex(seq), lambda d: d), intr.K, str(spec))


class _SeqIndex:
    """GT depth of a sequence as an indexable stack."""

    def __init__(self, seq):
        self.seq = seq

    def __len__(self) -> int:
        return len(self.seq)

    def __getitem__(self, i: int) -> np.ndarray:
        return self.seq.frame(i).depth


# --------------------------------------------------------------------------- depth
@dataclass
class _FrameOutcome:
    index: int
    frame: M.DepthFrame | None
    gt: np.ndarray


def _iter_depth_frames(pred, gt: GroundTruthDepth, min_depth: float, max_depth: float, median_scaling: bool,
                       warnings: list, label: str = "pred", progress: bool = True) -> Iterator[_FrameOutcome]:
    """Prepare every frame; frames that cannot be evaluated are yielded with frame=None and a warning."""
    from tqdm import tqdm

    if len(pred) != len(gt):
        raise ReconError(f"{label} has {len(pred)} frames but GT {gt.source} has {len(gt)}; "
                         "pass predictions for exactly the GT frames, in order")
    for i in tqdm(range(len(gt)), desc=f"eval {label}", unit="frame", disable=None if progress else True, leave=False):
        g = np.asarray(gt.frames[i], dtype=np.float64)
        p = np.asarray(pred[i], dtype=np.float64)
        f = M.prepare_depth_frame(p, g, min_depth, max_depth, median_scaling)
        if f.n_nonfinite_input:
            warnings.append({"frame": i, "kind": "nonfinite_pred", "count": f.n_nonfinite_input,
                             "message": f"{label} frame {i}: {f.n_nonfinite_input} NaN/inf predicted pixels "
                                        f"excluded ({f.n_excluded} GT-valid pixels dropped)"})
        if f.problem:
            kind = "no_valid_gt" if f.n_gt_valid == 0 else "no_valid_pred"
            warnings.append({"frame": i, "kind": kind, "count": 1,
                             "message": f"{label} frame {i}: {f.problem}; frame excluded"})
            yield _FrameOutcome(i, None, g)
        else:
            yield _FrameOutcome(i, f, g)


def _frame_common(f: M.DepthFrame) -> dict:
    return {"scale": f.scale, "n_valid": f.n_valid, "n_excluded": f.n_excluded, "n_nonfinite": f.n_nonfinite_input}


def _depth_per_frame(pred, gt: GroundTruthDepth, cfg, warnings: list, label: str) -> list[dict]:
    rows = []
    for o in _iter_depth_frames(pred, gt, cfg.min_depth, cfg.max_depth, cfg.median_scaling, warnings, label):
        if o.frame is None:
            continue
        m = M.depth_errors(o.gt[o.frame.mask], o.frame.pred[o.frame.mask])
        rows.append({"frame": o.index, **m, **_frame_common(o.frame)})
    return rows


def _summary(rows: list[dict], keys, source: str) -> dict:
    if not rows:
        raise ReconError(f"{source}: no frame could be evaluated (no valid GT/prediction pixel in any frame); "
                         "check --min-depth/--max-depth and the GT units (mm)")
    return {k: {"mean": float(np.mean([r[k] for r in rows])), "ci95": list(ci95([r[k] for r in rows]))} for k in keys}


def evaluate_depth(cfg: DepthEvalConfig) -> dict:
    """Table 2's depth evaluation. Returns a dict with exactly ``DEPTH_JSON_KEYS``:

    each of ``abs_rel sq_rel rmse rmse_log a1 a2 a3``: ``{"mean": m, "ci95": [lo, hi]}`` over the
    evaluated frames; ``n_frames`` (evaluated), ``n_frames_total``, ``n_frames_excluded``;
    ``per_frame``: list of ``{frame, <metrics>, scale, n_valid, n_excluded, n_nonfinite}``;
    ``warnings``: list of ``{frame, kind, count, message}`` with kind ``nonfinite_pred`` (count =
    NaN/inf pixels of the input), ``no_valid_gt`` or ``no_valid_pred`` (frame excluded);
    ``compare``: null, or ``{"pred", "n_frames", "metrics": {m: {"mean", "ci95", "mean_diff",
    "t_test_p", "wilcoxon_p"}}}`` for the second prediction on the frames valid in both
    (mean_diff = pred - compare); ``settings``: the config.
    """
    gt = load_gt_depth(cfg.gt, cfg.data_root)
    pred = load_pred_depth(cfg.pred, cfg.disp)
    warnings: list[dict] = []
    rows = _depth_per_frame(pred, gt, cfg, warnings, "pred")
    result = {**_summary(rows, M.DEPTH_METRICS, str(cfg.pred)), "n_frames": len(rows), "n_frames_total": len(gt),
              "n_frames_excluded": len(gt) - len(rows), "per_frame": rows, "warnings": warnings, "compare": None,
              "settings": asdict(cfg)}
    if cfg.compare:
        pred2 = load_pred_depth(cfg.compare, cfg.disp)
        rows2 = _depth_per_frame(pred2, gt, cfg, warnings, "compare")
        result["compare"] = _compare(rows, rows2, M.DEPTH_METRICS, cfg.compare)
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
def _is_mesh(path: str) -> bool:
    return Path(path).suffix.lower() in MESH_SUFFIXES


def evaluate_pointcloud(cfg: PointCloudEvalConfig) -> dict:
    """Table 9's point-cloud evaluation, or mesh-to-mesh distances when both inputs are meshes.

    Depth mode: exactly ``POINTCLOUD_JSON_KEYS``: ``mode`` = "depth"; each of ``accuracy sq_rel
    rmse_log completeness chamfer fscore`` as ``{"mean", "ci95"}`` (see
    ``recon.metrics.pointcloud_frame_metrics``; mm, fscore at ``tau``); ``n_frames``,
    ``n_frames_total``, ``n_frames_excluded``, ``per_frame`` (``{frame, <metrics>, scale, n_valid,
    n_excluded, n_nonfinite}``), ``warnings`` (as eval-depth), ``settings`` (config + the K used).
    Mesh mode: exactly ``MESH_JSON_KEYS``: ``mode`` = "mesh", ``accuracy completeness chamfer
    fscore precision recall`` (floats, ``recon.metrics.mesh_metrics``), ``n_pred_points``,
    ``n_gt_points``, ``settings``.
    """
    if _is_mesh(cfg.pred) or _is_mesh(cfg.gt):
        if not (_is_mesh(cfg.pred) and _is_mesh(cfg.gt)):
            raise ReconError(f"{cfg.pred} / {cfg.gt}: mesh mode needs meshes for both --pred and --gt")
        for p in (cfg.pred, cfg.gt):
            if not Path(p).is_file():
                raise ReconError(f"{p}: mesh not found")
        m = M.mesh_metrics(cfg.pred, cfg.gt, tau=cfg.tau, n_samples=cfg.samples, seed=cfg.seed,
                           crop_to_pred_bbox=cfg.crop_to_pred_bbox)
        return {"mode": "mesh", **m, "n_pred_points": int(cfg.samples), "n_gt_points": int(cfg.samples),
                "settings": asdict(cfg)}

    if cfg.stride < 1:
        raise ReconError(f"--stride {cfg.stride}: must be at least 1")
    gt = load_gt_depth(cfg.gt, cfg.data_root)
    pred = load_pred_depth(cfg.pred, cfg.disp)
    H, W = np.asarray(gt.frames[0]).shape
    if cfg.intrinsics:
        from recon.data.folder import read_intrinsics_file

        K = read_intrinsics_file(Path(cfg.intrinsics), W, H).K
    elif gt.K is not None:
        K = gt.K
    else:
        from recon.data.types import Intrinsics

        K = Intrinsics.scared_normalised(W, H).K
    warnings: list[dict] = []
    rows = []
    for o in _iter_depth_frames(pred, gt, cfg.min_depth, cfg.max_depth, cfg.median_scaling, warnings, "pred"):
        if o.frame is None:
            continue
        if o.gt.shape != (H, W):
            raise ReconError(f"{cfg.gt}: GT frame {o.index} is {o.gt.shape[1]}x{o.gt.shape[0]}, frame 0 is {W}x{H}; "
                             "all GT frames must share one resolution")
        f, g, Ks = M.subsample_frame(o.frame, o.gt, K, cfg.stride)
        if f.problem:
            warnings.append({"frame": o.index, "kind": "no_valid_pred", "count": 1,
                             "message": f"pred frame {o.index}: {f.problem}; frame excluded"})
            continue
        m = M.pointcloud_frame_metrics(f, g, Ks, cfg.tau)
        rows.append({"frame": o.index, **m, **_frame_common(f)})
    return {"mode": "depth", **_summary(rows, M.POINTCLOUD_METRICS, str(cfg.pred)), "n_frames": len(rows),
            "n_frames_total": len(gt), "n_frames_excluded": len(gt) - len(rows), "per_frame": rows,
            "warnings": warnings, "settings": {**asdict(cfg), "K": K.tolist()}}


# --------------------------------------------------------------------------- pose
def _check_T(T: np.ndarray, source: str) -> np.ndarray:
    T = np.array(T, dtype=np.float64)  # a writable copy (inputs may be read-only memmaps)
    if T.ndim != 3 or T.shape[1:] != (4, 4) or len(T) == 0:
        raise ReconError(f"{source}: poses must be an array (N, 4, 4), got shape {T.shape}")
    if not np.all(np.isfinite(T)):
        bad = np.unique(np.nonzero(~np.isfinite(T))[0]).tolist()
        raise ReconError(f"{source}: NaN/inf in poses {bad[:10]}; regenerate the trajectory")
    if not np.allclose(T[:, 3], [0, 0, 0, 1], atol=1e-6):
        raise ReconError(f"{source}: poses are not rigid 4x4 transforms (last row != [0 0 0 1])")
    return T


def load_trajectory(spec: str | Path, relative: bool = False, data_root: str | None = None) -> np.ndarray:
    """Camera-to-world poses (N, 4, 4) from any supported trajectory input (see module doc).

    ``relative``: a .npy/.npz array holds motions (N-1, 4, 4), entry i mapping camera i into
    camera i+1; they are chained with camera 0 at the origin.
    """
    from recon.geometry import chain_relative_poses_np

    path = Path(spec)
    if path.is_dir():
        if (path / "trajectory.txt").is_file():
            path = path / "trajectory.txt"
        elif (path / "poses.npy").is_file():
            path, relative = path / "poses.npy", True
        else:
            seq = _open_sequence(str(spec), data_root)
            if not seq.has_poses:
                raise ReconError(f"{spec}: folder has no trajectory.txt, poses.npy or GT poses")
            return _check_T(seq.poses(), str(spec))
    elif not path.is_file():
        seq = _open_sequence(str(spec), data_root)
        if not seq.has_poses:
            raise ReconError(f"{spec}: sequence has no GT poses")
        return _check_T(seq.poses(), str(spec))
    if path.suffix in (".npy", ".npz"):
        T = _check_T(np.asarray(_load_array(path, ("data", "poses"))), str(path))
        return chain_relative_poses_np(T) if relative else T
    from recon.trajectory import read_tum

    return _check_T(read_tum(path)[1], str(path))


def evaluate_pose(cfg: PoseEvalConfig) -> dict:
    """Ego-motion evaluation. Returns exactly ``POSE_JSON_KEYS``:

    ``ate_snippet`` / ``ate_snippet_sfmlearner`` / ``re_snippet``: ``{"mean", "std", "ci95"}``
    over all overlapping ``snippet``-frame windows (``recon.metrics.ate_snippets``: GT units;
    re in degrees); ``ate_sim3`` (RMSE after Umeyama Sim(3), GT units) and ``sim3_scale``;
    ``rpe_trans`` (GT units) / ``rpe_rot`` (degrees), RMSE of frame-to-frame errors after the
    Sim(3) scale; ``n_frames``, ``n_snippets``; ``per_snippet``: list of ``{start, ate,
    ate_sfmlearner, re, scale}``; ``plot``: the PNG path or null; ``settings``: the config.
    """
    pred = load_trajectory(cfg.pred, cfg.relative, cfg.data_root)
    gt = load_trajectory(cfg.gt, cfg.gt_relative, cfg.data_root)
    if len(pred) != len(gt):
        raise ReconError(f"{cfg.pred}: {len(pred)} poses but GT {cfg.gt} has {len(gt)}; trajectories must cover "
                         "the same frames (relative exports have one entry fewer: use --relative/--gt-relative)")
    if cfg.snippet < 2:
        raise ReconError(f"--snippet {cfg.snippet}: must be at least 2")
    if len(gt) < max(cfg.snippet, 3):
        raise ReconError(f"{cfg.gt}: {len(gt)} poses; need at least {max(cfg.snippet, 3)} for this evaluation")
    sn = M.ate_snippets(pred, gt, cfg.snippet)
    aligned, s = M.align_sim3(pred, gt)
    ate = M.ate_sim3(pred, gt)
    rpe = M.rpe(pred, gt, scale=s)
    plot = None
    if cfg.plot:
        from recon.io import write_atomic

        img = draw_trajectories(gt[:, :3, 3], aligned[:, :3, 3])
        write_atomic(cfg.plot, lambda p: _imwrite(p, img))
        plot = str(cfg.plot)
    per = [{"start": int(i), "ate": float(a), "ate_sfmlearner": float(b), "re": float(r), "scale": float(c)}
           for i, a, b, r, c in zip(sn.start, sn.ate, sn.ate_sfmlearner, sn.re, sn.scale)]
    return {"ate_snippet": summarize(sn.ate), "ate_snippet_sfmlearner": summarize(sn.ate_sfmlearner),
            "re_snippet": summarize(sn.re), "ate_sim3": ate, "sim3_scale": float(s), **rpe,
            "n_frames": len(gt), "n_snippets": len(per), "per_snippet": per, "plot": plot, "settings": asdict(cfg)}


def _imwrite(path: Path, img: np.ndarray) -> None:
    import cv2

    if not cv2.imwrite(str(path), img):
        raise ReconError(f"{path}: cannot write image; use a .png path in a writable folder")


def _nice_step(span: float) -> float:
    raw = span / 5.0 if span > 0 else 1.0
    mag = 10 ** np.floor(np.log10(raw))
    for m in (1, 2, 5, 10):
        if raw <= m * mag:
            return float(m * mag)
    return float(10 * mag)


def _panel(img: np.ndarray, x0: int, y0: int, w: int, h: int, curves, ax: tuple[int, int],
           labels: tuple[str, str], title: str) -> None:
    """Draw one 2-D view into img[y0:y0+h, x0:x0+w]: axes with ticks, labels and the curves.
    curves: list of ((N, 3) points, BGR colour, line width); ax: which coordinates go right / down."""
    import cv2

    font, black = cv2.FONT_HERSHEY_SIMPLEX, (0, 0, 0)
    ml, mr, mt, mb = 70, 20, 40, 50
    pw, ph = w - ml - mr, h - mt - mb
    allp = np.concatenate([c[0][:, list(ax)] for c in curves])
    lo, hi = allp.min(0), allp.max(0)
    span = float(max(hi - lo)) or 1.0
    centre = (lo + hi) / 2
    scale = min(pw, ph) / (span * 1.1)  # equal aspect

    def to_px(q):
        u = x0 + ml + pw / 2 + (q[:, 0] - centre[0]) * scale
        v = y0 + mt + ph / 2 + (q[:, 1] - centre[1]) * scale
        return np.stack([u, v], 1)

    cv2.rectangle(img, (x0 + ml, y0 + mt), (x0 + ml + pw, y0 + mt + ph), black, 1)
    step = _nice_step(span)
    for k, (npx, c0) in enumerate(((pw, centre[0]), (ph, centre[1]))):
        half = npx / 2 / scale
        for val in np.arange(np.ceil((c0 - half) / step) * step, c0 + half + 1e-9, step):
            val = round(val / step) * step + 0.0  # no "-0" or 1e-16 labels
            if k == 0:
                u = int(round(x0 + ml + pw / 2 + (val - c0) * scale))
                cv2.line(img, (u, y0 + mt + ph), (u, y0 + mt + ph + 5), black, 1)
                cv2.putText(img, f"{val:g}", (u - 15, y0 + mt + ph + 20), font, 0.4, black, 1, cv2.LINE_AA)
            else:
                v = int(round(y0 + mt + ph / 2 + (val - c0) * scale))
                cv2.line(img, (x0 + ml - 5, v), (x0 + ml, v), black, 1)
                cv2.putText(img, f"{val:g}", (x0 + 5, v + 4), font, 0.4, black, 1, cv2.LINE_AA)
    cv2.putText(img, labels[0], (x0 + ml + pw // 2 - 20, y0 + h - 10), font, 0.5, black, 1, cv2.LINE_AA)
    cv2.putText(img, labels[1], (x0 + 5, y0 + mt - 10), font, 0.5, black, 1, cv2.LINE_AA)
    cv2.putText(img, title, (x0 + ml + pw // 2 - 40, y0 + 22), font, 0.6, black, 1, cv2.LINE_AA)
    for pts, colour, width in curves:
        px = np.round(to_px(pts[:, list(ax)])).astype(np.int32)
        cv2.polylines(img, [px.reshape(-1, 1, 2)], False, colour, width, cv2.LINE_AA)
        cv2.circle(img, tuple(int(v) for v in px[0]), width + 2, colour, -1)


def draw_trajectories(gt_xyz: np.ndarray, pred_xyz: np.ndarray, size: tuple[int, int] = (1200, 600)) -> np.ndarray:
    """Two-panel BGR plot (uint8 (H, W, 3)) of GT (green) and aligned prediction (red) positions
    (N, 3), start marked with a dot: top view (x right, z down the page: looking down the camera's -y axis) and side view
    (z right, y down, OpenCV's y-down convention)."""
    import cv2

    W, H = size
    img = np.full((H, W, 3), 255, np.uint8)
    # GT wide underneath, prediction thin on top: both stay visible where they coincide
    curves = [(np.asarray(gt_xyz, float), (0, 160, 0), 3), (np.asarray(pred_xyz, float), (0, 0, 220), 1)]
    _panel(img, 0, 0, W // 2, H - 30, curves, (0, 2), ("x", "z"), "top view (x-z)")
    _panel(img, W // 2, 0, W // 2, H - 30, curves, (2, 1), ("z", "y"), "side view (z-y)")
    font = cv2.FONT_HERSHEY_SIMPLEX
    cv2.putText(img, "GT", (20, H - 10), font, 0.5, (0, 160, 0), 1, cv2.LINE_AA)
    cv2.putText(img, "prediction (Sim(3)-aligned)", (60, H - 10), font, 0.5, (0, 0, 220), 1, cv2.LINE_AA)
    return img


# --------------------------------------------------------------------------- export
def export_gt(sequence: str, out: str | Path, poses: bool = False, data_root: str | None = None,
              progress: bool = True) -> dict:
    """Write a sequence's GT in the reference's layout.

    ``out`` (.npz): key ``data`` = GT depth (N, H, W) float32 mm at the native resolution, 0
    where unknown (the reference's ``gt_depths.npz``). With ``poses``, a second file
    ``<out stem>_poses.npz`` with key ``data`` = relative GT poses (N-1, 4, 4) float64, entry
    i-1 = pose_i . pose_{i-1}^-1 = inv(T_i) @ T_{i-1} for camera-to-world T_i, i.e. it maps
    camera i-1 points into camera i (the reference's ``gt_poses_*.npz``; the same direction as
    ``recon predict``'s ``poses.npy``; evaluate with ``recon eval-pose --gt-relative``).
    Returns ``{"depth": path, "poses": path or None, "frames": N, "size": [W, H]}``.
    """
    from tqdm import tqdm

    from recon.io import save_npz_atomic

    out = Path(out)
    if out.suffix != ".npz":
        raise ReconError(f"{out}: output must be an .npz file")
    seq = _open_sequence(sequence, data_root)
    if not seq.has_depth:
        raise ReconError(f"{sequence}: sequence has no GT depth to export")
    if poses and not seq.has_poses:
        raise ReconError(f"{sequence}: sequence has no GT poses; drop --poses")
    depths = [np.nan_to_num(np.asarray(seq.frame(i).depth, dtype=np.float32), nan=0.0, posinf=0.0, neginf=0.0)
              for i in tqdm(range(len(seq)), desc="export GT", unit="frame", disable=None if progress else True, leave=False)]
    if len({d.shape for d in depths}) != 1:
        raise ReconError(f"{sequence}: GT depth frames differ in size; cannot stack them")
    pose_path = None
    if poses:
        T = _check_T(seq.poses(), sequence)
        rel = np.linalg.inv(T[1:]) @ T[:-1]
        pose_path = out.with_name(out.stem + "_poses.npz")
        save_npz_atomic(pose_path, data=rel)
    save_npz_atomic(out, data=np.stack(depths))
    H, W = depths[0].shape
    return {"depth": str(out), "poses": str(pose_path) if pose_path else None, "frames": len(depths), "size": [W, H]}


# --------------------------------------------------------------------------- text output
def markdown_table(result: dict, keys, title: str = "") -> str:
    """Markdown table of ``{"mean", "ci95"}`` entries (and the compare block if present)."""
    head = "| metric | mean | 95% CI |" + (" compare mean | t-test p | Wilcoxon p |" if result.get("compare") else "")
    sep = "|---|---|---|" + ("---|---|---|" if result.get("compare") else "")
    lines = ([f"### {title}", ""] if title else []) + [head, sep]
    for k in keys:
        v = result[k]
        line = f"| {k} | {v['mean']:.4f} | [{v['ci95'][0]:.4f}, {v['ci95'][1]:.4f}] |"
        if result.get("compare"):
            c = result["compare"]["metrics"][k]
            line += f" {c['mean']:.4f} | {c['t_test_p']:.3g} | {c['wilcoxon_p']:.3g} |"
        lines.append(line)
    return "\n".join(lines)
