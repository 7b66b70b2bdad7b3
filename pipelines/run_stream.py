"""Stage 2 of ``recon run``: the stream of per-frame estimates.

``estimate_frames(plan)`` reads the sequence in chunks of ``batch_size`` frames, runs DepthNet
batched on each chunk and PoseNet on its consecutive pairs (source = i, target = i - 1, so
``T_src_tgt`` maps camera i - 1 into camera i), scales depth and translations as the plan says,
chains the poses and yields one ``FrameEstimate`` per frame, in order. Pairs are consecutive
positions: where frame numbers are missing between them (``Sequence.gaps``) the motion is still
estimated from the two frames present, so the trajectory stays connected, and ``make_plan``
reports each such gap in the plan's notices (printed, and in ``summary.json``). A frame skipped as
bad (``--on-bad-frame skip``, ``recon.data.badframes``) is left out the same way: its neighbours
are paired across it and keep their indices and timestamps. Nothing is kept from
earlier chunks except the previous frame's image, pose and factor: memory does not grow with
the sequence.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Iterator

import numpy as np

from pipelines.run_plan import RunPlan, masked
from recon.data.badframes import SkippedFrame
from recon.errors import ReconError
from recon.evaluation import median_ratio  # the evaluated pixels of the depth protocol
from recon.geometry import chain_relative_poses_np, invert_transform_np


@dataclass
class FrameEstimate:
    """One frame's estimates, in the run's units (``plan.scale.units``).

    image: (H, W, 3) float32 RGB [0, 1] at the working size; depth: (H, W) float32 (0 = unknown,
    also everywhere outside the field of view ``plan.mask``: never fused, tracked or written) or None when no depth was estimated for this frame; T_world_cam: (4, 4) camera-to-world (None
    out of ``estimate_frames`` when PoseNet runs on demand: the tracker sets it);
    factor: network units -> run units used for this frame's depth (None without network depth);
    net_depth: (H, W) network units (unmasked); gt_depth: (H, W) mm (0 outside the field of view); gt_T_world_cam: (4, 4) mm;
    source_image: the previous frame's image (for the appearance outputs), None for frame 0;
    tracking: the tracker's diagnostics of this frame (``recon.tracking.ModelTracker.last``), None untracked.
    """

    index: int
    timestamp: float
    image: np.ndarray
    T_world_cam: np.ndarray | None  # None: left to the tracker (``RunPlan.posenet_on_demand``)
    is_keyframe: bool
    depth: np.ndarray | None = None
    factor: float | None = None
    net_depth: np.ndarray | None = None
    gt_depth: np.ndarray | None = None
    gt_T_world_cam: np.ndarray | None = None
    source_image: np.ndarray | None = None
    tracking: dict | None = None
    # (unit, uint16 steps) memo of ``depth_steps``; not an init field, so ``dataclasses.replace``
    # (e.g. with another depth) starts a new one
    _steps: tuple[float, np.ndarray] | None = field(default=None, init=False, repr=False, compare=False)

    def depth_steps(self, unit: float) -> np.ndarray | None:
        """The depth as (H, W) uint16 steps of ``unit`` (``depth_to_png``), None without depth.

        Computed once per frame and shared, so the depth PNG and the recording's depth image hold
        the same pixels."""
        if self.depth is None:
            return None
        if self._steps is None or self._steps[0] != unit:
            self._steps = (unit, depth_to_png(self.depth, unit))
        return self._steps[1]


def depth_to_png(depth: np.ndarray, unit: float) -> np.ndarray:
    """(H, W) depth -> uint16 in steps of ``unit`` (0 = unknown, saturating at 65535 units).

    The one conversion of run depth to steps (the depth PNGs, the recording): in float32 for
    float32 depth, the type the run's depth has."""
    d = np.where(np.isfinite(depth) & (depth > 0), depth, 0.0) / unit
    return np.clip(np.rint(d), 0, 65535).astype(np.uint16)


def check_finite(values: np.ndarray, what: str, frames: list[int], name: str) -> None:
    """values: (n, ...) per frame; raise naming the first frame with NaN/inf."""
    bad = ~np.isfinite(values.reshape(len(values), -1)).all(axis=1)
    if bad.any():
        i = frames[int(np.argmax(bad))]
        raise ReconError(f"{name} frame {i}: the network produced NaN/inf {what}; the weights are broken "
                         "(check the checkpoint or retrain); nothing was written")


class _Factors:
    """Per-frame depth factors and the translation factor of each pair (the target frame's
    factor, or the latest one when the target has no depth of its own)."""

    def __init__(self, plan: RunPlan, measured: list[float] | None = None):
        self.plan = plan
        self.latest: float | None = plan.scale.factor
        self.measured = measured if measured is not None else []  # per-frame GT ratios (gt mode; 8 bytes a frame)

    def frame(self, net_depth: np.ndarray | None, gt_depth: np.ndarray | None) -> float | None:
        if net_depth is None:
            return None
        if self.plan.scale.per_frame:
            r = median_ratio(net_depth, gt_depth) if gt_depth is not None else None
            f = r if r is not None else self.latest
            if r is not None:
                self.measured.append(r)
        else:
            f = self.plan.scale.factor
        if f is not None:
            self.latest = f
        return f


class _PoseChain:
    """Chains scaled relative motions into camera-to-world poses across chunks."""

    def __init__(self):
        self.last_T: np.ndarray | None = None
        self.last_image = None  # (3, H, W) tensor of the previous frame
        self.last_factor: float | None = None

    def extend(self, plan: RunPlan, images, idx: list[int], factors: list[float | None]) -> np.ndarray:
        """Camera-to-world (len(idx), 4, 4) of the chunk's frames. images: (n, 3, H, W) tensor."""
        import torch


        if self.last_image is None:
            src, tgt, tgt_factors = images[1:], images[:-1], factors[:-1]
            start, head = np.eye(4), [np.eye(4)]
        else:
            src, tgt = images, torch.cat([self.last_image[None], images[:-1]])
            tgt_factors = [self.last_factor] + factors[:-1]
            start, head = self.last_T, []
        out = np.stack(head) if head else np.zeros((0, 4, 4))
        if len(src):
            T = plan.predictor.relative_poses(src, tgt).cpu().numpy().astype(np.float64)
            check_finite(T, "pose", idx[len(head):], plan.name)
            fallback = next((f for f in factors if f is not None), None) or 1.0
            for k, f in enumerate(tgt_factors):
                T[k, :3, 3] *= f if f is not None else fallback
            chained = chain_relative_poses_np(T, start)[1:]
            out = np.concatenate([out, chained]) if len(out) else chained
        self.last_T, self.last_image = out[-1], images[-1]
        return out


def posenet_motion(plan: RunPlan, index: int, image: np.ndarray, previous: np.ndarray,
                   factor: float | None) -> np.ndarray:
    """PoseNet's motion of one frame pair, as the stream chains it: (4, 4) camera-i-to-camera-(i-1)
    (``T_world(i) = T_world(i-1) @ motion``), translation x ``factor`` (the previous frame's network
    units -> run units; 1 when None). image, previous: (H, W, 3) float32 RGB of frames ``index`` (i)
    and i-1."""
    import torch


    as_t = lambda a: torch.from_numpy(np.ascontiguousarray(a)).permute(2, 0, 1)[None]  # noqa: E731
    T = plan.predictor.relative_poses(as_t(image), as_t(previous)).cpu().numpy().astype(np.float64)
    check_finite(T, "pose", [index], plan.name)
    T[0, :3, 3] *= factor if factor is not None else 1.0
    return invert_transform_np(T[0])


def _carry(factors: list[float | None], previous: float | None) -> list[float | None]:
    """The latest known factor at or before each frame."""
    out, running = [], previous
    for f in factors:
        running = f if f is not None else running
        out.append(running)
    return out


def read_chunks(plan: RunPlan) -> Iterator[tuple[list[int], list, "torch.Tensor"]]:  # noqa: F821
    """(frame indices, Frames at the working size, images (n, 3, H, W) float32) per chunk of up to
    ``batch_size`` frames. A frame skipped as bad (``SkippedFrame``, ``--on-bad-frame skip``) is
    left out of its chunk, the others keep their indices (and so their timestamps); a chunk of
    skipped frames only is not yielded."""
    import torch

    step = plan.cfg.batch_size
    for c0 in range(0, plan.frames, step):
        idx, frames = [], []
        for i in range(c0, min(plan.frames, c0 + step)):
            try:
                frames.append(plan.frame(i, with_depth=plan.need_gt_depth))
            except SkippedFrame:
                continue
            idx.append(i)
        if not frames:
            continue
        images = torch.from_numpy(np.stack([f.image for f in frames])).permute(0, 3, 1, 2).contiguous()
        yield idx, frames, images


_END = object()


def read_ahead(items: Iterator, depth: int) -> Iterator:
    """``items`` produced by a background thread at most ``depth`` items ahead (decoding and
    resizing release the GIL, so reading overlaps the networks); errors are re-raised here.
    depth 0: no thread."""
    import queue
    import threading

    if depth <= 0:
        yield from items
        return
    q: queue.Queue = queue.Queue(maxsize=depth)
    stop = threading.Event()

    def put(x) -> bool:
        while not stop.is_set():
            try:
                q.put(x, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def work() -> None:
        try:
            for x in items:
                if not put(x):
                    return
        except BaseException as exc:  # handed to the consumer, raised there
            put(("__error__", exc))
        put(_END)

    thread = threading.Thread(target=work, name="recon-read-ahead", daemon=True)
    thread.start()
    try:
        while True:
            x = q.get()
            if x is _END:
                return
            if isinstance(x, tuple) and len(x) == 2 and x[0] == "__error__":
                raise x[1]
            yield x
    finally:
        stop.set()
        thread.join(timeout=5)


def estimate_frames(plan: RunPlan, timer=None, factor_log: list[float] | None = None) -> Iterator[FrameEstimate]:
    """Yield a ``FrameEstimate`` per frame of the plan, in order (see the module docstring).

    factor_log: a list that receives each per-frame GT ratio of the ``gt`` scale mode.
    """
    factors_of = _Factors(plan, factor_log)
    chain = _PoseChain()
    prev_image_np = None
    chunks = read_ahead(read_chunks(plan), plan.read_ahead)
    while True:
        t = timer.start() if timer else None
        chunk = next(chunks, None)
        if chunk is None:
            return
        idx, frames, images = chunk
        t = timer.lap("read", t) if timer else None  # with read-ahead: the wait for the reader
        net_depth: dict[int, np.ndarray] = {}
        sel = [j for j, i in enumerate(idx) if plan.runs_depth_on(i)]
        if sel:
            d = plan.predictor.depth(images[sel])[:, 0].cpu().numpy()
            check_finite(d, "depth", [idx[j] for j in sel], plan.name)
            net_depth = {j: d[k] for k, j in enumerate(sel)}
        t = timer.lap("depth", t) if timer else None
        factors = [factors_of.frame(net_depth.get(j), f.depth) for j, f in enumerate(frames)]
        carried = _carry(factors, chain.last_factor)
        if plan.pose_source == "gt":
            T_world = np.stack([f.T_world_cam for f in frames])
            if not np.all(np.isfinite(T_world)):
                raise ReconError(f"{plan.name}: NaN/inf in the GT poses of frames {idx[0]}-{idx[-1]}; check the pose files")
        elif plan.posenet_on_demand:
            T_world = [None] * len(frames)
        else:
            T_world = chain.extend(plan, images, idx, carried)
        chain.last_factor = carried[-1]
        if timer:
            timer.lap("pose", t)
        for j, f in enumerate(frames):
            nd = net_depth.get(j)
            if plan.depth_source == "gt":
                depth = f.depth.astype(np.float32)  # already 0 outside the field of view (``RunPlan.frame``)
            else:
                depth = masked((nd * factors[j]).astype(np.float32), plan.mask) if nd is not None else None
            yield FrameEstimate(index=idx[j], timestamp=float(plan.timestamps[idx[j]]), image=f.image,
                                T_world_cam=T_world[j], is_keyframe=plan.is_keyframe(idx[j]), depth=depth,
                                factor=factors[j], net_depth=nd, gt_depth=f.depth, gt_T_world_cam=f.T_world_cam,
                                source_image=prev_image_np)
            prev_image_np = f.image
