"""Prediction: per-frame disparity/depth and consecutive relative poses for any input recon reads.

    summary = predict(PredictConfig(weights="weights/", input="clip.mp4", out="pred/"))

``input`` is what ``recon.data.open_sequence`` opens (a video file, an image folder, one image,
``scared/...``, ``hamlyn/...``, ``synthetic/...`` specs, the SCARED download layout), opened
without requiring intrinsics: predict needs no camera model, but frames are undistorted when
distortion coefficients are known (from the sequence or ``intrinsics``) unless ``undistort`` is off.

Network size: ``size`` if given, else the weights' trained input size (``recon.checkpoints.
load_weights``: the one size rule ``run`` uses too). Frames of another aspect are cropped to it
(``fit``), centred on the field of view, as ``recon run`` does (``recon.data.intrinsics.working_view``).

Writes to ``out``: ``disp.npy`` (N, H, W) float32, the scale-0 sigmoid disparity at the network
resolution; ``depth.npy`` (N, H, W) float32, ``disp_to_depth`` with min 0.1 / max 150 (network
units); for N >= 2 frames ``poses.npy`` (M, 4, 4) float64, one entry per pair of consecutive
frame numbers (a, a+1): PoseNet on (source = frame a+1, target = frame a), channel order
[source, target], as a matrix ``pose_vec_to_matrix(axis_angle, translation)`` (not inverted): it
maps camera-a points into camera a+1 (``T_next_prev``, ready for ``geometry.chain_relative_poses``),
and ``pose_frames.npy`` (M, 2) int64, the frame numbers (a, a+1) of each entry. Frames pair by
number (``Sequence.frame_ids``): where a frame is missing (SCARED / Hamlyn numbered files) the
motion across the gap is left out and reported (``skipped_motions``, ``notices``), so M = N - 1
minus the gaps, as ``recon export-gt --poses`` pairs GT; a frame skipped as bad
(``bad_frames``, ``--on-bad-frame skip``) has NaN rows in disp / depth and no motion to or from it;
``timestamps.npy`` (N,) float64 seconds when the input knows them (videos: i / fps, or each
frame's own time for a variable frame rate); with ``png`` colour-mapped disparity
images ``png/<frame>.png``; ``mask.png``, the field of view at the network size (``mask``: 255 =
valid; disparity and depth are 0 outside it); and ``predict.json`` with provenance, settings, the input's summary and
frame names (paths relative, never absolute). Results stream to disk (memory does not grow with
N) and are published only when every frame succeeded: on an error nothing is left in ``out``.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
import time
from dataclasses import asdict, dataclass
from typing import Literal
from pathlib import Path

import numpy as np
import torch

from pipelines.engine_option import EngineName, engine_option
from pipelines.view_info import fov_info, view_info
from pipelines.view_options import (FitChoice, data_root_option, fit_option, intrinsics_option, mask_option,
                                    undistort_option)
from recon.cliargs import option
from recon import geometry
from recon.checkpoints import load_weights
from recon.config import parse_size as parse_wxh
from recon.data.badframes import BadFrameConfig, SkippedFrame, guard_frames
from recon.data.intrinsics import working_view
from recon.errors import ReconError
from recon.fov import resolve_fov
from recon.geometry import disp_to_depth
from recon.inference import Predictor, resolve_device
from recon.io import current_umask, replace_together, write_image, write_json_atomic, writing
from recon.lock import MARKER, claim_output, output_lock, overwrite_option
from recon.progress import progress_bar
from recon.provenance import display_path, provenance
from recon.validate import output_folder
from recon.data import open_sequence
from recon import validate as V

OUTPUT_NAMES = ("disp.npy", "depth.npy", "poses.npy", "pose_frames.npy", "timestamps.npy", "png",
                "mask.png")  # + predict.json


@dataclass
class PredictConfig:
    """``recon predict``'s settings; each field declares its flag (``recon.cliargs``)."""

    weights: str = option(help="reference weights folder, recon checkpoint (.ckpt/.pth), or demo (the shipped demo "
                          "model); loaded with torch.load(weights_only=True), files that would run code are refused")
    input: str = option(help="a video, an image, a folder of ordered frames (png/jpg/bmp, natural sort order), or a "
                        "sequence spec/folder as for `recon run --sequence`", aliases=("--sequence", "-s"))
    out: str = option(help="output folder (created if missing; see --overwrite)")
    size: tuple[int, int] | None = option(None, "network input size, multiples of 32", metavar="WxH",
                                          parse=lambda text: parse_network_size(text),
                                          default_text="the size the weights were trained at (a reference folder's "
                                                       "encoder.pth width/height, a recon checkpoint's training "
                                                       "size), else 320x256")
    device: Literal["auto", "cpu", "cuda"] = option("auto", "auto = cuda when available, else cpu")
    precision: Literal["auto", "fp32", "bf16", "fp16"] = option(
        "auto", "auto = bf16 on CPUs with AVX512-BF16/AMX and on CUDA (fp16 on older GPUs), else fp32; fp32 = exact "
        "reference arithmetic")
    engine: EngineName = engine_option()
    batch_size: int = option(8, "frames per forward pass")
    png: bool = option(False, "also write colour-mapped disparity PNGs to OUT/png/")
    pose_scale: float | None = option(None, "PoseNet output scale: 0.001 for AF-SfMLearner weights (used for "
                                      "reference folders when not given; a recon checkpoint keeps its own), 0.01 for "
                                      "Monodepth2 weights")
    monodepth2: bool = option(False, "weights are Monodepth2's own: normalise inputs with (x - 0.45) / 0.225 inside "
                              "the encoders as Monodepth2 does, and use pose scale 0.01 unless --pose-scale is given")
    progress: bool = option(True, "show a progress bar (drawn only when stderr is a terminal)")
    data_root: str | None = data_root_option()
    intrinsics: str | None = intrinsics_option()
    undistort: bool = undistort_option()
    mask: str = mask_option()
    fit: FitChoice = fit_option()
    overwrite: bool = overwrite_option()
    bad_frames: BadFrameConfig = option(default_factory=BadFrameConfig)


def parse_network_size(text: str) -> tuple[int, int]:
    """'320x256' -> (320, 256) (``recon.config.parse_size``, the one WxH parser), then the networks'
    range: multiples of 32, at least 64."""
    return check_size(parse_wxh(text))


def check_size(size: tuple[int, int]) -> tuple[int, int]:
    w, h = int(size[0]), int(size[1])
    # at 1/32 the features must be >= 2 pixels for the decoder's reflection padding
    if w < 64 or h < 64 or w % 32 or h % 32:
        raise ReconError(f"--size {w}x{h}: width and height must be multiples of 32 and at least 64 (e.g. 320x256)")
    return w, h


def colorize_disparity(disp: np.ndarray) -> np.ndarray:
    """disp: (H, W) -> (H, W, 3) uint8 BGR (OpenCV magma), normalised per frame to its 95th
    percentile like Monodepth2's visualisation (near = bright)."""
    import cv2

    vmin, vmax = float(disp.min()), float(np.percentile(disp, 95))
    scaled = np.clip((disp - vmin) / max(vmax - vmin, 1e-12), 0, 1)
    return cv2.applyColorMap((scaled * 255).astype(np.uint8), cv2.COLORMAP_MAGMA)


def open_input(cfg: PredictConfig):
    """The sequence ``cfg.input`` names, opened without requiring intrinsics."""
    return open_sequence(cfg.input, cfg.data_root, intrinsics=cfg.intrinsics, undistort=cfg.undistort,
                         require_intrinsics=False)


def frame_names(seq) -> list[str]:
    """File names of an image sequence, else zero-padded frame indices (videos, archives)."""
    files = getattr(seq, "files", None)
    if files is not None and len(files) == len(seq):
        return [Path(f).name for f in files]
    return [f"{i:06d}" for i in range(len(seq))]


def _load_batch(seq, indices: range, view) -> tuple[list[int], torch.Tensor | None]:
    """(positions read, (B, 3, H, W) float32 RGB in [0, 1] at the network size, undistorted as the
    sequence says and cut to the working view's box (``recon.data.intrinsics.WorkingView``)); frames
    skipped as bad (``recon.data.badframes``) are left out (None when all are)."""
    kept, imgs = [], []
    for i in indices:
        try:
            if view.is_whole_frame:
                imgs.append(seq.frame(i, size=view.size, with_depth=False).image)
            else:
                imgs.append(view.image(seq.frame(i, with_depth=False).image))
        except SkippedFrame:
            continue
        kept.append(i)
    if not imgs:
        return kept, None
    return kept, torch.from_numpy(np.stack(imgs)).permute(0, 3, 1, 2).contiguous()


def _load_weights(cfg: PredictConfig):
    overrides = {"pose_scale": cfg.pose_scale}
    if cfg.monodepth2:
        overrides = {"normalize_input": True, "pose_scale": 0.01 if cfg.pose_scale is None else cfg.pose_scale}
    return load_weights(cfg.weights, "cpu", **overrides)


class _Outputs:
    """Staging folder inside ``out``: arrays are written there as frames come, then moved into
    ``out`` together; on an error the stage is removed and ``out`` is untouched."""

    def __init__(self, out: Path, n: int, size: tuple[int, int], png: bool):
        # folders made here (out and missing parents, deepest first) are removed again if nothing is published
        self._made = [p for p in (out, *out.parents) if not p.exists()]
        self.out = output_folder("--out", out)
        with writing(out, "the staging folder"):
            self.stage = Path(tempfile.mkdtemp(prefix=".predict.", dir=out))
        w, h = size
        try:
            self.disp = self._array(self.stage / "disp.npy", (n, h, w), "the disparities")
            self.depth = self._array(self.stage / "depth.npy", (n, h, w), "the depth maps")
            self.png_dir = self.stage / "png" if png else None
            if self.png_dir is not None:
                self.png_dir.mkdir()
        except BaseException:
            self.discard()
            raise

    @staticmethod
    def _array(path: Path, shape: tuple[int, ...], what: str) -> np.ndarray:
        """A float32 ``.npy`` memmap of ``shape`` whose disk blocks are reserved now: a memmap page
        the disk cannot hold would kill the process with SIGBUS when written, so a full disk
        fails here, with an OSError."""
        with writing(path, what):
            array = np.lib.format.open_memmap(path, mode="w+", dtype=np.float32, shape=shape)
            with open(path, "r+b") as f:
                os.posix_fallocate(f.fileno(), 0, os.fstat(f.fileno()).st_size)
        return array

    def write_png(self, name: str, disp: np.ndarray) -> None:
        path = self.png_dir / f"{Path(name).stem}.png"
        with writing(path, "a disparity PNG"):
            write_image(path, colorize_disparity(disp))

    def stage_arrays(self, arrays: dict[str, np.ndarray]) -> dict[str, str]:
        """Flush the memmaps and write ``arrays`` (name -> array) into the stage; returns the
        outputs (name -> file or ``folder/``, relative to ``out``)."""

        self.disp.flush()
        self.depth.flush()
        del self.disp, self.depth  # release the memmaps before renaming (portable)
        for name, array in arrays.items():
            with writing(self.stage / f"{name}.npy", f"the {name}"):
                np.save(self.stage / f"{name}.npy", array)
        return {p.stem: p.name + ("/" if p.is_dir() else "") for p in sorted(self.stage.iterdir())}

    def publish(self, summary: dict, claim) -> None:
        """Write ``summary`` as ``predict.json`` and the folder's marker (``claim``: a
        ``recon.lock.OutputClaim``) and move everything into ``out``, all or none
        (``recon.io.replace_together``), removing what an earlier run into the same folder wrote
        and this one did not, and what ``--overwrite`` replaces (``claim.replaced``)."""
        with writing(self.stage / "predict.json", "the summary"):
            write_json_atomic(self.stage / "predict.json", summary)
        entries = [p.name for p in self.stage.iterdir()]
        with writing(self.stage / MARKER, "the output marker"):
            claim.mark(entries, into=self.stage)
        mode = 0o666 & ~current_umask()  # mkdtemp/memmap files would otherwise keep 0600
        staged = sorted(self.stage.iterdir())
        for p in staged:
            if p.is_dir():
                for f in p.iterdir():
                    f.chmod(mode)
                p.chmod(0o777 & ~current_umask())
            else:
                p.chmod(mode)
        names = {p.name for p in staged}
        with writing(self.out, "moving the outputs into place"):
            replace_together([(p, self.out / p.name) for p in staged],
                             [self.out / n for n in (*OUTPUT_NAMES, *claim.replaced) if n not in names],
                             backup_dir=self.stage / ".previous")
        self.stage.rmdir()

    def discard(self) -> None:
        shutil.rmtree(self.stage, ignore_errors=True)
        with contextlib.suppress(OSError):  # only while still empty
            for folder in self._made:
                folder.rmdir()


def _run(seq, predictor, view, mask, batch_size: int, outputs: _Outputs, names: list[str],
         progress: bool) -> np.ndarray:
    """Disparity of every frame into ``outputs`` (and PNGs), 0 outside the (H, W) bool ``mask``
    (None: all valid), NaN for a frame skipped as bad; returns the (N-1, 4, 4) poses of the pairs
    (k, k+1), NaN where either frame was skipped."""

    n = len(seq)
    poses = np.full((max(n - 1, 0), 4, 4), np.nan)
    prev: tuple[int, torch.Tensor] | None = None  # position and image of the last frame read
    with progress_bar(total=n, enabled=progress, desc="predict", unit="frame") as bar:
        for start in range(0, n, batch_size):
            idx = range(start, min(start + batch_size, n))
            kept, images = _load_batch(seq, idx, view)
            for i in sorted(set(idx) - set(kept)):  # skipped as bad: no prediction
                outputs.disp[i] = np.nan
                outputs.depth[i] = np.nan
            bar.update(len(idx))
            if images is None:
                continue
            disp = predictor.disparity(images)[:, 0].numpy().astype(np.float32)
            depth = disp_to_depth(disp.astype(np.float64))[1]
            if mask is not None:  # outside the field of view: unknown (0)
                disp, depth = np.where(mask, disp, np.float32(0)), np.where(mask, depth, 0.0)
            outputs.disp[kept] = disp
            outputs.depth[kept] = depth
            if outputs.png_dir is not None:
                for i, d in zip(kept, disp):
                    outputs.write_png(names[i], d)
            pos = ([prev[0]] if prev is not None else []) + kept
            frames = images if prev is None else torch.cat([prev[1], images])
            pairs = [k for k in range(len(pos) - 1) if pos[k + 1] == pos[k] + 1]  # none across a skipped frame
            if pairs:  # (source = k+1, target = k)
                T = predictor.relative_poses(frames[[k + 1 for k in pairs]], frames[pairs]).numpy()
                poses[[pos[k] for k in pairs]] = T
            prev = (kept[-1], images[-1:])
    return poses.astype(np.float64)


def _working_view(cfg: PredictConfig, seq, size: tuple[int, int]):
    """(field of view at the native size, ``WorkingView``, (H, W) bool working mask or None): as
    ``recon run`` decides them (``pipelines.run_plan.working_camera``), without a camera model."""

    fov = resolve_fov(cfg.mask, seq)
    view = working_view(fov.size, size, fov.box, fit=cfg.fit)
    mask = view.mask(fov.mask)
    return fov, view, (None if mask.all() else mask)


def predict(cfg: PredictConfig) -> dict:
    """Run DepthNet (every frame) and PoseNet (consecutive pairs) and write the outputs; returns
    the summary also written to ``predict.json``."""

    V.at_least("--batch-size", cfg.batch_size, 1)
    V.positive("--pose-scale", cfg.pose_scale)
    V.output_folder("--out", cfg.out, create=False)  # before the slow part; created when publishing
    claim_output(cfg.out, "recon predict", cfg.overwrite, legacy=("predict.json",))  # refused, untouched
    size = check_size(cfg.size) if cfg.size else None
    seq = open_input(cfg)
    weights = _load_weights(cfg)
    size = size or check_size(weights.input_size)
    predictor = Predictor(weights.networks, device=resolve_device(cfg.device), precision=cfg.precision,
                          batch_size=cfg.batch_size, engine=cfg.engine)
    out = Path(cfg.out)
    fov, view, mask = _working_view(cfg, seq, size)
    lock = output_lock(out, "recon predict").acquire()  # one writer per --out
    try:
        claim = claim_output(out, "recon predict", cfg.overwrite, legacy=("predict.json",))  # again, locked
        summary = _predict_locked(cfg, seq, predictor, weights, view, fov, mask, size, claim)
    finally:
        lock.release()
    return summary


def _predict_locked(cfg: PredictConfig, seq, predictor, weights, view, fov, mask, size, claim) -> dict:
    """The predictions into ``cfg.out`` (under its lock), ``predict.json`` and the folder's marker."""
    names, n, out = frame_names(seq), len(seq), Path(cfg.out)
    gaps = seq.gaps()
    bad = guard_frames(seq, cfg.bad_frames)  # --on-bad-frame: skip (up to --max-bad-frames) or fail
    timestamps = seq.timestamps()
    start = time.perf_counter()
    outputs = None
    try:
        outputs = _Outputs(out, n, size, cfg.png)  # (removes its stage itself if it fails)
        from recon.fov import write_mask_png

        with writing(outputs.stage / "mask.png", "the field-of-view mask"):
            write_mask_png(outputs.stage / "mask.png", mask if mask is not None else np.ones(size[::-1], bool))
        poses = _run(seq, predictor, view, mask, cfg.batch_size, outputs, names, cfg.progress)
        seconds = time.perf_counter() - start
        # pairs by frame number: none across a missing frame, none to or from a skipped one
        keep = [k for k in seq.one_frame_pairs() if np.isfinite(poses[k]).all()]
        ids = seq.frame_ids
        arrays = {"poses": poses[keep],
                  "pose_frames": np.array([[ids[k], ids[k + 1]] for k in keep], np.int64).reshape(-1, 2)} if n >= 2 else {}
        if timestamps is not None:
            arrays["timestamps"] = np.asarray(timestamps, np.float64)
        written = outputs.stage_arrays(arrays)
        summary = _summary(cfg, weights, seq, predictor, names, n, arrays, gaps, bad, seconds, written, fov, view,
                           mask, size, claim)
        outputs.publish(summary, claim)
    except BaseException:
        if outputs is not None:
            outputs.discard()
        raise

    return summary


def _summary(cfg: PredictConfig, weights, seq, predictor, names: list[str], n: int, arrays: dict, gaps, bad,
             seconds: float, written: dict, fov, view, mask, size, claim) -> dict:
    """``predict.json``: provenance, settings, input, outputs, poses' convention, field of view."""
    settings = {**asdict(cfg), "size": list(size)}
    for key in ("weights", "input", "out", "intrinsics"):
        if settings[key] is not None and (key != "intrinsics" or Path(settings[key]).is_file()):
            settings[key] = display_path(settings[key])
    summary = {
        "command": "predict",
        "provenance": provenance(weights=weights.path, weights_sha256=weights.sha256()),
        "settings": settings,
        "size_source": "--size" if cfg.size else weights.input_size_source,
        "weights_source": weights.source,
        "net_config": weights.net_config,
        "input": seq.summary(),
        "device": str(predictor.device),
        "precision": predictor.precision,
        "engine": {"requested": cfg.engine, **{k: d.to_dict() for k, d in predictor.engine_decisions.items()}},
        "frames": names,
        "num_frames": n,
        "num_poses": int(arrays["poses"].shape[0]) if n >= 2 else 0,
        "skipped_motions": [{"from": a, "to": b} for a, b in gaps],
        "bad_frames": bad.to_dict() if bad is not None else None,
        "notices": [f"{len(gaps)} of {n - 1} motions skipped: a frame is missing between them (e.g. frame "
                    f"{gaps[0][0]} -> {gaps[0][1]}); poses.npy holds one-frame motions only (pose_frames.npy)"]
        if gaps else [],
        "fps": getattr(seq, "fps", None),
        "pose_convention": "poses[j] = T_next_prev for pose_frames[j] = (a, a+1): maps camera-a points into "
                           "camera a+1 (PoseNet on source = frame a+1, target = frame a; Monodepth2 M = T R)",
        "depth_range": [geometry.MIN_DEPTH, geometry.MAX_DEPTH],
        "seconds": round(seconds, 3),
        "frames_per_second": round(n / max(seconds, 1e-9), 2),
        "outputs": written,
        "fov": fov_info(cfg.mask, fov, mask, mask_png=None).to_dict(),
        "view": view_info(view, fov).to_dict(),
    }
    if bad is not None and bad.notice():
        summary["notices"].append(bad.notice() + "; their rows of disp.npy / depth.npy are NaN")
    summary["notices"] += predictor.notices
    if fov.shape != "none":
        summary["notices"].append(f"field of view (--mask): {fov.describe()}")
    if not view.is_whole_frame:
        summary["notices"].append(view.describe() + " (not squashed)")
    if claim.notice():
        summary["notices"].append(claim.notice())
    return summary
