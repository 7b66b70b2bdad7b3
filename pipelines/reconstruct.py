"""Reconstruction: a frame stream -> depth + poses -> median scaling -> TSDF -> mesh, cloud, trajectory.

    from pipelines.reconstruct import RunConfig, reconstruct
    summary = reconstruct(RunConfig(sequence="scared/d1k1", weights="weights/"))

The sequence is read in chunks of ``batch_size`` frames; DepthNet runs batched on each chunk
and PoseNet on its consecutive pairs (source = i+1, target = i, so ``T`` maps camera i into
camera i+1 and ``T_world_{i+1} = T_world_i @ inv(T)``). Per-frame depth goes straight to disk
(``depth/%06d.png`` and a raw float32 file that becomes ``depth.npz``); only the poses (N, 4, 4),
the scale factors and per-frame metrics are kept, so memory does not grow with the sequence.

Scale (network depth is up to scale):

* ``per-frame-gt`` (sequence has GT depth, default): each frame's depth is multiplied by its
  median ratio ``median(gt) / median(pred)`` (the paper's protocol). The translation of the pair
  (i -> i+1) is multiplied by the factor of the pair's *target* frame i (the frame whose depth
  PoseNet's translation is consistent with in training), or by the latest factor available when
  frame i has no depth (``depth_on_keyframes_only``).
* ``fixed`` (``--scale S``): one global factor for depth and translations.
* ``estimated`` (``--no-gt-scale`` on a sequence with GT): one global factor, the median of the
  per-frame ratios of the first ``SCALE_ESTIMATE_FRAMES`` frames with depth.
* ``none`` (no GT, no ``--scale``): factor 1, with a warning that the output is up to scale.

Outputs in ``out`` (default ``outputs/<sequence name>``), all written to a hidden staging folder
and renamed into place at the end, so a killed run leaves no partial file:
``mesh.ply``, ``points.ply``, ``trajectory.txt`` (TUM, camera-to-world, mm),
``depth/%06d.png`` (uint16, units of 0.01 mm, i.e. depth_mm = png / 100, 0 = unknown, saturating
at 655.35 mm; the depth used for fusion before the ``max_depth`` cap), ``depth.npz`` (``depth``:
(M, H, W) float32 mm, ``frames``: (M,) the frame index of each map), ``summary.json`` and
``recording.rrd``.
"""

from __future__ import annotations

import os
import shutil
import sys
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np

from recon.errors import ReconError

DEMO_SEQUENCE = "synthetic/demo"
DEMO_WEIGHTS = Path(__file__).resolve().parent.parent / "recon" / "assets" / "demo.ckpt"
SCALE_ESTIMATE_FRAMES = 5
DEPTH_PNG_UNIT_MM = 0.01  # depth/%06d.png stores depth / 0.01 mm as uint16
_STAGING_PREFIX = ".recon-partial-"


@dataclass
class RunConfig:
    """Settings of ``recon run`` (``None`` = derived from the data or the weights)."""

    sequence: str = DEMO_SEQUENCE  # spec (scared/d1k1, synthetic/NAME, ...) or folder
    data_root: str | None = None  # --data-root, else $RECON_DATA, else ./data
    weights: str | None = None  # checkpoint file or reference weights folder; None = demo weights
    out: str | None = None  # output folder; None = outputs/<sequence name>
    device: Literal["auto", "cpu", "cuda"] = "auto"
    precision: Literal["auto", "fp32", "bf16", "fp16"] = "auto"  # network inference precision
    depth_source: Literal["net", "gt"] = "net"
    pose_source: Literal["net", "gt"] = "net"
    gt_scale: bool = True  # per-frame median scaling against GT depth when present
    scale: float | None = None  # one global depth/translation scale (overrides gt_scale)
    max_depth: float = 150.0  # mm; depth beyond is not back-projected nor fused
    stride: int = 1  # fuse (and record) every stride-th frame
    depth_on_keyframes_only: bool = False  # run DepthNet on keyframes only (fast path)
    voxel_size: float | None = None  # mm; None = clamp(median depth / 80, 0.25, 4)
    truncation: float | None = None  # mm; None = 5 voxels
    block_count: int = 20000  # TSDF voxel budget, blocks of 16^3 voxels
    min_weight: float | None = None  # marching-cubes weight threshold; None = min(3, keyframes)
    points_voxel: float | None = None  # points.ply voxel size in mm; None = the TSDF voxel
    batch_size: int = 8  # frames per network batch (and per read chunk)
    size: tuple[int, int] | None = None  # working (W, H); None = the network's input size, or native
    max_frames: int | None = None  # use only the first N frames
    recording: bool = True  # write recording.rrd
    spawn: bool = False  # also stream to a spawned rerun viewer
    appearance: bool = True  # log AFNet/OFNet outputs on keyframes when the weights have them
    appearance_every: int = 10  # ... on every N-th keyframe: three extra network passes each, for viewing only
    evaluate: bool = True  # depth / pose / mesh metrics against GT when present
    eval_samples: int = 20000  # mesh-metric query samples (the KD-tree side gets 10x)
    progress: bool = True
    verbose: bool = True


@dataclass
class _Timer:
    seconds: dict[str, float] = field(default_factory=lambda: {k: 0.0 for k in
                                      ("setup", "read", "depth", "pose", "fusion", "writing", "recording",
                                       "evaluation")})

    def add(self, stage: str, t0: float) -> float:
        now = time.perf_counter()
        self.seconds[stage] = self.seconds.get(stage, 0.0) + now - t0
        return now


# --------------------------------------------------------------------------- helpers
def _say(cfg: RunConfig, msg: str) -> None:
    if cfg.verbose:
        print(msg, flush=True)


def ensure_demo_sequence(data_root: str | None = None, verbose: bool = True) -> Path:
    """The demo's synthetic sequence folder, generated first if missing or made by another
    version of the generator (the demo model is trained on the current one)."""
    from recon.data import resolve_data_root
    from recon.synth import SynthConfig, generate, sequence_is_current

    folder = resolve_data_root(data_root) / "synthetic" / "demo"
    if not sequence_is_current(folder):
        if verbose:
            why = "made by an older generator" if (folder / "sequence.json").is_file() else "first run only"
            print(f"Generating the synthetic demo sequence in {folder} ({why}) ...", flush=True)
        generate(SynthConfig(), folder, progress=verbose, overwrite=True)
    return folder


def _depth_to_png(depth: np.ndarray) -> np.ndarray:
    """(H, W) mm -> uint16 in units of 0.01 mm (0 = unknown, saturating at 655.35 mm)."""
    d = np.where(np.isfinite(depth) & (depth > 0), depth, 0.0) / DEPTH_PNG_UNIT_MM
    return np.clip(np.rint(d), 0, 65535).astype(np.uint16)


def _write_depth_npz(path: Path, raw_path: Path, shape: tuple[int, int, int], frames: np.ndarray) -> None:
    """Stream the raw float32 maps into an (uncompressed) .npz without loading them."""
    import zipfile

    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_STORED, allowZip64=True) as zf:
        with zf.open("depth.npy", "w", force_zip64=True) as f:
            np.lib.format.write_array_header_2_0(f, {"descr": "<f4", "fortran_order": False, "shape": tuple(shape)})
            with open(raw_path, "rb") as src:
                shutil.copyfileobj(src, f, 16 << 20)
        with zf.open("frames.npy", "w") as f:
            np.lib.format.write_array(f, np.asarray(frames, np.int64))


def _clean_stale_staging(out: Path) -> None:
    """Remove staging folders of runs that were killed (their pid is gone)."""
    for p in out.glob(_STAGING_PREFIX + "*"):
        try:
            pid = int(p.name[len(_STAGING_PREFIX):].split("-")[0])
            os.kill(pid, 0)
        except ProcessLookupError:
            shutil.rmtree(p, ignore_errors=True)
        except (ValueError, PermissionError):
            pass


def _network_size(info: dict) -> tuple[int, int]:
    """Input (W, H) the weights were trained at: the reference folder's, a training config's
    ``data.width/height``, else the paper's 320x256."""
    if info.get("size"):
        return int(info["size"][0]), int(info["size"][1])
    data = (info.get("config") or {}).get("data") or {}
    if isinstance(data, dict) and data.get("width") and data.get("height"):
        return int(data["width"]), int(data["height"])
    return 320, 256


def _chmod_like_umask(paths: list[Path]) -> None:
    """Give published files the usual permissions (temporary files are created 0600)."""
    mask = os.umask(0)
    os.umask(mask)
    for p in paths:
        try:
            os.chmod(p, 0o666 & ~mask)
        except OSError:
            pass


def _to_hwc(x) -> np.ndarray:
    """Tensor (C, H, W) / (1, C, H, W) -> numpy (H, W, C) (or (H, W) for C = 1)."""
    a = x.detach().float().cpu().numpy()
    if a.ndim == 4:
        a = a[0]
    a = np.moveaxis(a, 0, -1)
    return a[..., 0] if a.shape[-1] == 1 else a


def _check_finite(values: np.ndarray, what: str, frames: list[int], seq_name: str) -> None:
    """values: (n, ...) per frame; raise naming the first frame with NaN/inf."""
    bad = ~np.isfinite(values.reshape(len(values), -1)).all(axis=1)
    if bad.any():
        i = frames[int(np.argmax(bad))]
        raise ReconError(f"{seq_name} frame {i}: the network produced NaN/inf {what}; the weights are broken "
                         "(check the checkpoint or retrain); nothing was fused")


class _Scaler:
    """Turns network depth into mm and keeps the factors (see the module docstring)."""

    def __init__(self, mode: str, fixed: float = 1.0, max_depth: float = 150.0):
        self.mode = mode
        self.factor = fixed
        self.max_depth = max_depth
        self.per_frame: dict[int, float] = {}
        self._estimate: list[float] = []
        self.last: float | None = fixed if mode in ("fixed", "none") else None

    @property
    def needs_ratio(self) -> bool:
        """Whether the next frame's factor depends on its median ratio."""
        return self.mode == "per-frame-gt" or (self.mode == "estimated" and len(self._estimate) < SCALE_ESTIMATE_FRAMES)

    def ratio(self, pred: np.ndarray, gt: np.ndarray | None) -> float | None:
        """``median(gt) / median(pred)`` over the pixels the depth metrics evaluate (GT in
        (1e-3, max_depth), pred finite and positive); None without GT or without such a pixel."""
        from recon.metrics import median_scale

        if gt is None:
            return None
        mask = np.isfinite(gt) & (gt > 1e-3) & (gt < self.max_depth) & np.isfinite(pred) & (pred > 0)
        if not mask.any():
            return None
        return median_scale(pred, gt, mask)

    def frame_factor(self, i: int, ratio: float | None) -> float:
        """Factor of frame i, given its median ratio (``ratio``; None when unknown or not needed)."""
        if self.mode == "per-frame-gt":
            f = ratio if ratio is not None else (self.last if self.last is not None else 1.0)
        elif self.mode == "estimated":
            if len(self._estimate) < SCALE_ESTIMATE_FRAMES and ratio is not None:
                self._estimate.append(ratio)
                self.factor = float(np.median(self._estimate))
            f = self.factor
        else:
            f = self.factor
        self.per_frame[i] = float(f)
        self.last = float(f)
        return float(f)

    def summary(self) -> dict:
        v = np.array(list(self.per_frame.values())) if self.per_frame else np.array([self.factor])
        out = {"mode": self.mode, "median": float(np.median(v)), "min": float(v.min()), "max": float(v.max()),
               "translation": ("factor of the pair's target frame (latest available factor when it has no depth)"
                               if self.mode == "per-frame-gt" else "the global factor")}
        if self.mode in ("fixed", "estimated", "none"):
            out["factor"] = float(self.factor)
        out["per_frame"] = {str(k): round(v, 6) for k, v in self.per_frame.items()}
        return out


# --------------------------------------------------------------------------- pipeline
def reconstruct(cfg: RunConfig) -> dict:
    """Run the whole reconstruction; returns the summary (also written to ``summary.json``)."""
    import cv2
    import torch
    from tqdm import tqdm

    from recon.config import to_dict
    from recon.data import open_sequence
    from recon.fusion import TSDFVolume, default_voxel_size
    from recon.geometry import chain_relative_poses_np
    from recon.io import write_json_atomic
    from recon.pointcloud import (VoxelCloudAccumulator, depth_to_world_points, pixel_step, voxel_downsample,
                                  write_ply)
    from recon.trajectory import write_tum

    if cfg.stride < 1:
        raise ReconError(f"--stride {cfg.stride}: must be >= 1")
    if cfg.batch_size < 1:
        raise ReconError(f"--batch-size {cfg.batch_size}: must be >= 1")
    if cfg.max_depth <= 0:
        raise ReconError(f"--max-depth {cfg.max_depth}: must be positive (mm)")
    if cfg.scale is not None and not (np.isfinite(cfg.scale) and cfg.scale > 0):
        raise ReconError(f"--scale {cfg.scale}: must be a positive number")

    # ---- sequence (the default generates the synthetic demo on first use; not timed)
    if cfg.sequence == DEMO_SEQUENCE:
        ensure_demo_sequence(cfg.data_root, cfg.verbose)
    t_start = time.perf_counter()
    timer = _Timer()
    seq = open_sequence(cfg.sequence, cfg.data_root)
    n_frames = len(seq) if cfg.max_frames is None else min(len(seq), int(cfg.max_frames))
    if n_frames < 1:
        raise ReconError(f"{cfg.sequence}: the sequence has no frames")

    # ---- weights and sources
    depth_source, pose_source = cfg.depth_source, cfg.pose_source
    weights = cfg.weights
    notices: list[str] = []
    if (depth_source == "net" or pose_source == "net") and weights is None:
        if DEMO_WEIGHTS.is_file():
            weights = str(DEMO_WEIGHTS)
        elif seq.has_depth and seq.has_poses:
            depth_source, pose_source = "gt", "gt"
            notices.append(f"NOTICE: no --weights given and the demo weights {DEMO_WEIGHTS} are not there yet; "
                           "reconstructing from the sequence's GT depth and poses (oracle mode) instead")
        else:
            raise ReconError(f"{cfg.sequence}: no --weights given and no demo weights at {DEMO_WEIGHTS}; "
                             "pass --weights CHECKPOINT_OR_FOLDER")
    if depth_source == "gt" and not seq.has_depth:
        raise ReconError(f"{cfg.sequence}: --depth-source gt but the sequence has no GT depth; use --depth-source net")
    if pose_source == "gt" and not seq.has_poses:
        raise ReconError(f"{cfg.sequence}: --pose-source gt but the sequence has no GT poses; use --pose-source net")
    for n in notices:
        _say(cfg, n)

    if cfg.scale is not None:
        scale_mode = "fixed"
    elif seq.has_depth and cfg.gt_scale:
        scale_mode = "per-frame-gt"
    elif seq.has_depth:
        scale_mode = "estimated"
    else:
        scale_mode = "none"
    uses_net = depth_source == "net" or pose_source == "net"
    if not uses_net:
        scale_mode = "fixed" if cfg.scale is not None else "gt"
    elif scale_mode == "none":
        msg = (f"{cfg.sequence} has no GT depth and no --scale was given: depth and trajectory are up to "
               "scale (factor 1)")
        warnings.warn(msg, stacklevel=2)
        _say(cfg, "WARNING: " + msg)
    # DepthNet also runs in pose-only mode when the translation scale comes from depth.
    need_net_depth = depth_source == "net" or (pose_source == "net" and scale_mode in ("per-frame-gt", "estimated"))
    need_gt_depth = seq.has_depth and (depth_source == "gt" or scale_mode in ("per-frame-gt", "estimated")
                                       or cfg.evaluate)

    predictor, net_info, has_flow_nets = None, {}, False
    if uses_net:
        from recon.checkpoints import load_networks
        from recon.inference import Predictor, resolve_device

        torch_device = resolve_device(cfg.device)  # "cuda" without a GPU -> a one-line error
        networks, net_info = load_networks(weights, device=torch_device)
        predictor = Predictor(networks, device=torch_device, precision=cfg.precision, batch_size=cfg.batch_size)
        has_flow_nets = getattr(networks, "af", None) is not None and getattr(networks, "of", None) is not None
    if cfg.size is not None:
        size = (int(cfg.size[0]), int(cfg.size[1]))
    elif uses_net:
        size = _network_size(net_info)
    else:
        size = seq.intrinsics.size
    K = seq.intrinsics.scaled(*size).K if tuple(size) != tuple(seq.intrinsics.size) else seq.intrinsics.K
    W, H = size

    # ---- outputs: everything goes to a staging folder first
    out = Path(cfg.out) if cfg.out else Path("outputs") / str(seq.name).replace(os.sep, "_").replace("/", "_")
    out.mkdir(parents=True, exist_ok=True)
    _clean_stale_staging(out)
    stage = out / f"{_STAGING_PREFIX}{os.getpid()}-{int(time.time() * 1000) % 10**9}"
    (stage / "depth").mkdir(parents=True)
    raw_depth_path = stage / "depth.f32"

    rec = None
    try:
        if cfg.recording:
            from recon import viz

            rec = viz.open_recording(stage / "recording.rrd", spawn=cfg.spawn, application_id="recon")

        scaler = _Scaler(scale_mode if uses_net else "fixed", cfg.scale or 1.0, cfg.max_depth)
        T_world = np.zeros((n_frames, 4, 4), np.float64)
        depth_frames: list[int] = []
        keyframes: list[int] = []
        depth_rows: list[dict] = []
        tsdf = None
        voxel = cfg.voxel_size
        cloud_acc = seen_acc = None
        prev_image = None  # (3, H, W) tensor of the previous frame, carried across chunks
        prev_factor = None
        png_params = [cv2.IMWRITE_PNG_COMPRESSION, 1]
        import open3d  # noqa: F401  (imported here so its start-up cost counts as setup, not fusion)

        timer.add("setup", t_start)
        bar = tqdm(total=n_frames, desc=f"recon run {seq.name}", unit="frame", disable=not cfg.progress,
                   file=sys.stderr)
        raw_f = open(raw_depth_path, "wb")
        for c0 in range(0, n_frames, cfg.batch_size):
            idx = list(range(c0, min(n_frames, c0 + cfg.batch_size)))
            t0 = time.perf_counter()
            frames = [seq.frame(i, size=size, with_depth=need_gt_depth) for i in idx]
            images = torch.from_numpy(np.stack([f.image for f in frames])).permute(0, 3, 1, 2).contiguous()
            t0 = timer.add("read", t0)
            is_key = [i % cfg.stride == 0 for i in idx]

            # depth
            net_depth: dict[int, np.ndarray] = {}
            if need_net_depth:
                sel = [j for j in range(len(idx)) if is_key[j] or not cfg.depth_on_keyframes_only]
                if sel:
                    depth_b = predictor.depth(images[sel])[:, 0].cpu().numpy()
                    _check_finite(depth_b, "depth", [idx[j] for j in sel], seq.name)
                    for k, j in enumerate(sel):
                        net_depth[j] = depth_b[k]
            t0 = timer.add("depth", t0)

            # scale factors and final depth per frame
            depths: dict[int, np.ndarray] = {}
            factors: dict[int, float] = {}
            ratios: dict[int, float | None] = {}  # each frame's median ratio, for the scaler and the metrics
            for j, f in enumerate(frames):
                if j in net_depth:
                    if f.depth is not None and (scaler.needs_ratio or cfg.evaluate):
                        ratios[j] = scaler.ratio(net_depth[j], f.depth)
                    factors[j] = scaler.frame_factor(idx[j], ratios.get(j))
                if depth_source == "gt":
                    depths[j] = f.depth.astype(np.float32)
                elif j in net_depth:
                    depths[j] = (net_depth[j] * factors[j]).astype(np.float32)

            # Latest factor at or before each frame of the chunk (for the translations).
            carry: list[float | None] = []
            running = prev_factor
            for j in range(len(idx)):
                running = factors.get(j, running)
                carry.append(running)

            # poses
            chunk_prev = prev_image
            if pose_source == "gt":
                for j, f in enumerate(frames):
                    T_world[idx[j]] = f.T_world_cam
                if not np.all(np.isfinite(T_world[idx])):
                    raise ReconError(f"{seq.name}: NaN/inf in the GT poses of frames {idx[0]}-{idx[-1]}; check the pose files")
            else:
                tgt = torch.cat([prev_image[None], images[:-1]]) if prev_image is not None else images[:-1]
                src = images if prev_image is not None else images[1:]
                first = 0 if prev_image is not None else 1
                if first == 1:
                    T_world[0] = np.eye(4)
                if len(src):
                    # Pairs (source = i, target = i-1): T_src_tgt[k] maps camera i-1 into camera i,
                    # the T_next_prev that chain_relative_poses takes.
                    T_src_tgt = predictor.relative_poses(src, tgt).cpu().numpy().astype(np.float64)
                    _check_finite(T_src_tgt, "pose", idx[first:], seq.name)
                    for k, j in enumerate(range(first, len(idx))):
                        # Translation scale: the factor of the pair's target frame i-1.
                        f_t = carry[j - 1] if j >= 1 else prev_factor
                        if f_t is None:
                            f_t = next((c for c in carry if c is not None), None) or scaler.factor
                        T_src_tgt[k, :3, 3] *= f_t
                    i0 = idx[first] - 1  # the last frame with a pose: the chain starts there
                    T_world[i0 : idx[-1] + 1] = chain_relative_poses_np(T_src_tgt, T_world[i0])
            prev_image = images[-1]
            prev_factor = carry[-1]
            t0 = timer.add("pose", t0)

            # per-frame outputs, fusion, recording
            for j, f in enumerate(frames):
                i = idx[j]
                d = depths.get(j)
                t0 = time.perf_counter()
                if d is not None:
                    cv2.imwrite(str(stage / "depth" / f"{i:06d}.png"), _depth_to_png(d), png_params)
                    raw_f.write(np.ascontiguousarray(d, np.float32).tobytes())
                    depth_frames.append(i)
                t0 = timer.add("writing", t0)
                if cfg.evaluate and j in net_depth and f.depth is not None:
                    from recon.metrics import depth_metrics

                    r = ratios.get(j)
                    if r is not None:  # None: no evaluable GT pixel in this frame
                        # Median scaling with the ratio computed above (same pixels as the metrics').
                        row = depth_metrics(net_depth[j] * r, f.depth, max_depth=cfg.max_depth,
                                            median_scaling=False)
                        row["frame"] = i
                        depth_rows.append(row)
                    t0 = timer.add("evaluation", t0)
                if not is_key[j] or d is None:
                    continue
                if tsdf is None:
                    valid = d[np.isfinite(d) & (d > 0) & (d <= cfg.max_depth)]
                    if voxel is None and not valid.size:
                        continue  # nothing to size the voxels from yet: wait for a keyframe with depth
                    if voxel is None:
                        voxel = default_voxel_size(float(np.median(valid)) if valid.size else float("nan"))
                    tsdf = TSDFVolume(voxel, cfg.truncation, cfg.block_count, cfg.max_depth, cfg.device)
                    # Back-project every step-th pixel: the clouds are one point per voxel anyway.
                    step = pixel_step(cfg.points_voxel or voxel, float(np.median(valid)), float(max(K[0, 0], K[1, 1])))
                    cloud_acc = VoxelCloudAccumulator(cfg.points_voxel or voxel)
                    if cfg.evaluate and seq.has_depth and seq.has_poses:
                        seen_acc = VoxelCloudAccumulator(voxel)
                d_fuse = np.where(np.isfinite(d) & (d <= cfg.max_depth), d, 0.0).astype(np.float32)
                if tsdf.integrate(d_fuse, f.image, K, T_world[i]):
                    keyframes.append(i)
                cloud = depth_to_world_points(d_fuse, f.image, K, T_world[i], cfg.max_depth, step=step)
                cloud_acc.add(cloud)
                t0 = timer.add("fusion", t0)
                if seen_acc is not None and f.depth is not None and f.T_world_cam is not None:
                    seen_acc.add(depth_to_world_points(f.depth, f.image, K, f.T_world_cam, cfg.max_depth, step=step))
                    t0 = timer.add("evaluation", t0)
                if rec is not None:
                    viz.set_frame(rec, i)
                    viz.log_camera(rec, T_world[i], K, size, f.image, d)
                    viz.log_trajectory(rec, T_world[: i + 1, :3, 3])
                    small = voxel_downsample(cloud, 2.0 * voxel)
                    viz.log_points(rec, f"kf_{i:06d}", small.points, small.colors, radius=0.5 * voxel)
                    k = len(keyframes) - 1  # this keyframe's number: log the 2nd, then every N-th
                    if cfg.appearance and has_flow_nets and i > 0 and k >= 1 and \
                            (k - 1) % max(cfg.appearance_every, 1) == 0:
                        src_img = images[j - 1] if j > 0 else chunk_prev
                        app = predictor.appearance(src_img[None], images[j][None])
                        viz.log_appearance(rec, _to_hwc(app.af), _to_hwc(app.of), _to_hwc(app.visibility),
                                           _to_hwc(app.refined))
                    timer.add("recording", t0)
            bar.update(len(idx))
        bar.close()
        raw_f.close()
        if tsdf is None:
            raise ReconError(f"{cfg.sequence}: nothing was integrated into the TSDF (no keyframe has depth within "
                             f"--max-depth {cfg.max_depth:g} mm); check --max-depth, --stride and the depth source")

        # ---- surface
        t0 = time.perf_counter()
        mesh = tsdf.extract_mesh(cfg.min_weight)
        fused = cloud_acc.cloud()
        t0 = timer.add("fusion", t0)

        # ---- write (into the staging folder)
        write_ply(stage / "mesh.ply", mesh.vertices, mesh.colors, mesh.faces)
        write_ply(stage / "points.ply", fused.points, fused.colors)
        write_tum(stage / "trajectory.txt", T_world)
        _write_depth_npz(stage / "depth.npz", raw_depth_path, (len(depth_frames), H, W), np.asarray(depth_frames))
        raw_depth_path.unlink()
        t0 = timer.add("writing", t0)

        # ---- evaluation
        evaluation: dict = {}
        if cfg.evaluate:
            evaluation = _evaluate(cfg, seq, mesh, depth_rows, T_world, seen_acc, pose_source, n_frames)
            t0 = timer.add("evaluation", t0)

        if rec is not None:
            viz.set_frame(rec, n_frames - 1)
            viz.log_mesh(rec, mesh.vertices, mesh.faces, mesh.colors)
            viz.close_recording(rec)
            rec = None
            t0 = timer.add("recording", t0)

        elapsed = time.perf_counter() - t_start
        summary = {
            "sequence": cfg.sequence, "name": seq.name, "root": str(seq.root) if seq.root else None,
            "frames": n_frames, "keyframes": len(keyframes), "depth_maps": len(depth_frames),
            "size": [W, H], "K": K.tolist(),
            "depth_source": depth_source, "pose_source": pose_source,
            "weights": str(weights) if uses_net else None,
            "notices": notices,
            "scale": scaler.summary() if uses_net else {"mode": "gt"},
            "fusion": {"voxel_size_mm": voxel, "truncation_mm": tsdf.truncation, "block_count": cfg.block_count,
                       "active_blocks": tsdf.active_blocks, "device": str(tsdf.device), "stride": cfg.stride,
                       "max_depth_mm": cfg.max_depth,
                       "min_weight": cfg.min_weight if cfg.min_weight is not None else float(min(3, tsdf.frames))},
            "mesh": {"vertices": int(len(mesh.vertices)), "faces": int(len(mesh.faces))},
            "points": int(len(fused)),
            "points_pixel_step": step,
            "depth_png_unit_mm": DEPTH_PNG_UNIT_MM,
            "timings_s": {k: round(v, 4) for k, v in timer.seconds.items()},
            "total_s": round(elapsed, 4),
            "frames_per_s": round(n_frames / elapsed, 3),
            "frames_per_s_after_setup": round(n_frames / max(elapsed - timer.seconds["setup"], 1e-9), 3),
            "evaluation": evaluation,
            "settings": to_dict(cfg),
        }
        write_json_atomic(stage / "summary.json", summary)

        # ---- publish: rename staged files into place (each rename is atomic)
        names = ["depth.npz", "points.ply", "trajectory.txt"] + (["recording.rrd"] if cfg.recording else []) \
            + ["mesh.ply", "summary.json"]
        old_depth = out / f".depth-old-{os.getpid()}"
        if (out / "depth").exists():
            os.replace(out / "depth", old_depth)
        os.replace(stage / "depth", out / "depth")
        shutil.rmtree(old_depth, ignore_errors=True)
        for name in names:
            os.replace(stage / name, out / name)
        _chmod_like_umask([out / n for n in names])
        summary["outputs"] = {n: str(out / n) for n in names + ["depth"]}
        return summary
    finally:
        if rec is not None:
            try:
                rec.disconnect()
            except Exception:  # already failing; the staging folder is removed below
                pass
        shutil.rmtree(stage, ignore_errors=True)


def _evaluate(cfg: RunConfig, seq, mesh, depth_rows: list[dict], T_world: np.ndarray, seen_acc,
              pose_source: str, n_frames: int) -> dict:
    """Depth metrics (mean over frames), ATE, and mesh accuracy/completeness when GT exists."""
    from recon import metrics

    out: dict = {}
    if depth_rows:
        keys = [k for k in metrics.DEPTH_METRICS if k in depth_rows[0]]
        out["depth"] = {k: float(np.mean([r[k] for r in depth_rows])) for k in keys}
        out["depth"]["frames"] = len(depth_rows)
    if pose_source == "net" and seq.has_poses and n_frames >= 3:
        gt = np.stack([seq._load_pose(i) for i in range(n_frames)])
        out["pose"] = {"ate_sim3_mm": metrics.ate_sim3(T_world, gt)}
        if n_frames >= 5:
            sn = metrics.ate_snippets(T_world, gt, 5)
            out["pose"].update({"ate_5frame_mm": float(sn.ate.mean()), "ate_5frame_std_mm": float(sn.ate.std()),
                                "re_5frame_deg": float(sn.re.mean())})
    gt_mesh = getattr(seq, "gt_mesh_path", None)
    if gt_mesh is not None and Path(gt_mesh).is_file():
        import trimesh

        pred = trimesh.Trimesh(mesh.vertices, mesh.faces, process=False)
        gt = trimesh.load(str(gt_mesh), force="mesh", process=False)
        # Sample the GT only near the reconstruction (bounding box + 5 mm): sampling the whole
        # GT mesh would make the samples too sparse and bias the accuracy upwards.
        lo, hi = mesh.vertices.min(0) - 5.0, mesh.vertices.max(0) + 5.0
        near = np.all((gt.triangles_center >= lo) & (gt.triangles_center <= hi), axis=1)
        if near.any():
            gt = gt.submesh([np.flatnonzero(near)], append=True)
        # One-directional nearest-neighbour means (the definitions of metrics.cloud_metrics'
        # accuracy / completeness): the dense side is the KD-tree, the sparse side the queries.
        from scipy.spatial import cKDTree

        n = int(cfg.eval_samples)
        d_acc = cKDTree(metrics.sample_mesh(gt, 10 * n, seed=1)).query(metrics.sample_mesh(pred, n, seed=0))[0]
        res = {"accuracy_mm": float(d_acc.mean()), "precision_1mm": float(np.mean(d_acc < 1.0))}
        if seen_acc is not None:
            seen = seen_acc.cloud()
            if len(seen):
                d_comp = cKDTree(metrics.sample_mesh(pred, 10 * n, seed=2)).query(seen.points)[0]
                res.update({"completeness_mm": float(d_comp.mean()), "recall_1mm": float(np.mean(d_comp < 1.0)),
                            "completeness_reference": "GT depth of the keyframes (1 voxel apart), back-projected "
                                                      "with GT poses"})
        res["frame"] = ("GT world (first camera)" if pose_source == "gt"
                        else "estimated trajectory, anchored at frame 0, not aligned to GT")
        out["mesh"] = res
    return out
