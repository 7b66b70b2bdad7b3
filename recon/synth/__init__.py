"""Synthetic endoscopy sequences with exact ground truth (``recon synth``).

``generate(SynthConfig(...), out_dir)`` builds a tissue mesh (``abdomen`` or ``colon``), a
smooth camera trajectory inside it, ray-casts every frame with Open3D and writes a SCARED-style
tree: RGB frames, per-pixel XYZ ground truth (mm, current camera), ``camera-pose`` per frame,
the calibration, ``gt_mesh.ply`` (mm, first camera's frame) and ``sequence.json``.

The world frame of everything written is the first (left) camera's frame. Intrinsics follow
the SCARED normalisation: fx = 0.82 W, fy = 1.02 H, cx = 0.5 W, cy = 0.5 H. The output is
deterministic for a given config (identical PNG bytes for the same seed).
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Iterator, Literal, get_args

import numpy as np

from recon.errors import ReconError

Scene = Literal["abdomen", "colon"]
LightingName = Literal["constant", "endoscope", "severe"]
Layout = Literal["scared", "scared-download"]
SCENES: tuple[str, ...] = get_args(Scene)
LIGHTING_NAMES: tuple[str, ...] = get_args(LightingName)
LAYOUTS: tuple[str, ...] = get_args(Layout)
GENERATOR_VERSION = 2  # 2: anti-aliased texture and a lens blur
STEREO_BASELINE_MM = 4.0  # right camera of the download layout: left camera moved +4 mm along x
MIN_SIZE, MAX_SIZE = 32, 4096


@dataclass
class SynthConfig:
    """What to generate."""

    scene: Scene = "abdomen"  # abdomen: tissue surface seen from 40-110 mm; colon: tube traversed from inside
    lighting: LightingName = "endoscope"  # constant | endoscope | severe (see recon.synth.render)
    frames: int = 60  # number of frames
    width: int = 320  # image width in pixels (even, 32-4096)
    height: int = 256  # image height in pixels (even, 32-4096)
    seed: int = 0  # scene, texture, trajectory and noise seed (>= 0)
    layout: Layout = "scared"  # scared: extracted PNG/TIFF/JSON tree; scared-download: video + archives

    def validate(self) -> "SynthConfig":
        """Raise ReconError (one line, naming the value and the fix) for invalid fields."""
        for field, value, choices in (("scene", self.scene, SCENES), ("lighting", self.lighting, LIGHTING_NAMES),
                                      ("layout", self.layout, LAYOUTS)):
            if value not in choices:
                raise ReconError(f"--{field} {value!r}: unknown {field}; choose one of {', '.join(choices)}")
        for field, value in (("width", self.width), ("height", self.height)):
            if not isinstance(value, (int, np.integer)) or not MIN_SIZE <= value <= MAX_SIZE or value % 2:
                raise ReconError(f"--size: {field} {value!r} is invalid; width and height must be even integers "
                                 f"in {MIN_SIZE}-{MAX_SIZE} (e.g. --size 320x256)")
        if not isinstance(self.frames, (int, np.integer)) or not 1 <= self.frames <= 100000:
            raise ReconError(f"--frames {self.frames!r}: must be an integer in 1-100000")
        if not isinstance(self.seed, (int, np.integer)) or self.seed < 0:
            raise ReconError(f"--seed {self.seed!r}: must be a non-negative integer")
        return self

    @property
    def K(self) -> np.ndarray:
        """(3, 3) intrinsics at the written resolution (SCARED normalisation)."""
        from recon.data.types import Intrinsics

        return Intrinsics.scared_normalised(self.width, self.height).K


def sequence_is_current(folder: str | os.PathLike, frames: int | None = None) -> bool:
    """True when ``folder`` holds a sequence written by this generator version (and, if given,
    with ``frames`` frames); False when it is missing, unreadable or made by another version."""
    try:
        meta = json.loads((Path(folder) / "sequence.json").read_text())
    except (OSError, ValueError):
        return False
    return meta.get("version") == GENERATOR_VERSION and (frames is None or meta.get("frames") == frames)


def parse_size(text: str) -> tuple[int, int]:
    """``"320x256"`` -> ``(320, 256)``; ReconError for anything else or an invalid size."""
    from recon.config import parse_size as parse_wxh

    w, h = parse_wxh(text)
    SynthConfig(width=w, height=h).validate()
    return w, h


# --------------------------------------------------------------------------- scene set-up
SCENE_DEFAULTS = {
    # reference distance of the light falloff (mm): radiance at that distance = albedo * cos
    "abdomen": {"ref_distance": 70.0},
    "colon": {"ref_distance": 20.0},
}
COLON_VISIBLE = 220.0  # mm of tube kept beyond the last look-at point


def build_world(cfg: SynthConfig):
    """The mesh and T_world_cam (N, 4, 4) in the scene's own world frame."""
    from recon.synth import scene, trajectory

    rng = np.random.default_rng([int(cfg.seed), 0x5C])
    step = float(rng.uniform(1.5, 2.5))  # mm per frame
    if cfg.scene == "abdomen":
        mesh = scene.abdomen_mesh(cfg.seed)
        poses = trajectory.abdomen_trajectory(cfg.seed, cfg.frames, step)
    else:
        radius = float(rng.uniform(15.0, 18.0))
        length = trajectory.COLON_START + cfg.frames * step + trajectory.COLON_LOOK_AHEAD + COLON_VISIBLE
        centreline = scene.colon_centreline(cfg.seed, length)
        mesh = scene.colon_mesh(cfg.seed, centreline, radius)
        poses = trajectory.colon_trajectory(cfg.seed, cfg.frames, step, centreline)
    return mesh, poses


def to_first_camera(mesh, T_world_cam: np.ndarray):
    """Re-express mesh and poses in the first camera's frame; vertices rounded to float32.

    The rounded vertices are the ones both ray-cast and written to ``gt_mesh.ply``.
    """
    from recon.geometry import invert_transform_np
    from recon.synth.scene import Mesh

    T_first_world = invert_transform_np(T_world_cam[0])
    from recon.synth.render import rows_times

    v = rows_times(mesh.vertices, T_first_world[:3, :3].T) + T_first_world[:3, 3]
    poses = T_first_world[None] @ T_world_cam
    poses[0] = np.eye(4)
    return Mesh(v.astype(np.float32).astype(np.float64), mesh.faces), poses


def _prepare_destination(out_dir: Path, overwrite: bool) -> None:
    if out_dir.exists() and not out_dir.is_dir():
        raise ReconError(f"{out_dir}: exists and is not a folder; choose another --out")
    if out_dir.is_dir() and any(out_dir.iterdir()) and not overwrite:
        raise ReconError(f"{out_dir}: folder exists and is not empty; pass --overwrite or choose another --out")


def _move_into_place(tmp: Path, out_dir: Path) -> None:
    if out_dir.is_dir():
        trash = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.old-", dir=out_dir.parent))
        os.replace(out_dir, trash / "old")
        os.replace(tmp, out_dir)
        shutil.rmtree(trash, ignore_errors=True)
    else:
        os.replace(tmp, out_dir)


def _stats(values: np.ndarray) -> dict:
    if values.size == 0:
        return {"min": 0.0, "median": 0.0, "max": 0.0}
    return {"min": float(values.min()), "median": float(np.median(values)), "max": float(values.max())}


# --------------------------------------------------------------------------- generation
@dataclass
class RenderedFrame:
    """One rendered frame. left/right: (H, W, 3) uint8 RGB (right only when asked for);
    hit: the left view's ray cast (depth, camera-frame points, valid mask);
    T_first_cam: (4, 4) camera-to-first-camera, mm."""

    index: int
    left: np.ndarray
    right: np.ndarray | None
    hit: object
    T_first_cam: np.ndarray


class SyntheticScene:
    """A config's mesh and trajectory, both in the first camera's frame, and their rendering.

    ``mesh``: ``recon.synth.scene.Mesh`` (float32-exact vertices, mm); ``poses``: (N, 4, 4)
    T_first_cam. ``frames()`` renders them one by one without writing anything.
    """

    def __init__(self, cfg: SynthConfig):
        self.cfg = cfg.validate()
        self.mesh, self.poses = to_first_camera(*build_world(cfg))

    def frames(self, progress: bool = False, right_view: bool = False) -> Iterator[RenderedFrame]:
        from tqdm import tqdm

        from recon.synth.render import (AE_JITTER, AE_RATE, LIGHTINGS, Renderer, exposure_for, median_level,
                                        optical_blur, sensor, tone_map)
        from recon.synth.texture import PALETTES, SolidTexture

        cfg = self.cfg
        renderer = Renderer(self.mesh, SolidTexture(cfg.seed, PALETTES[cfg.scene]), cfg.K, cfg.width, cfg.height)
        lighting = LIGHTINGS[cfg.lighting]
        ref = SCENE_DEFAULTS[cfg.scene]["ref_distance"]
        T_cam_right = np.eye(4)
        T_cam_right[0, 3] = STEREO_BASELINE_MM
        exposure = None  # None under constant lighting; else set from frame 0
        target = None
        ae_rng = np.random.default_rng([int(cfg.seed), 0xAE])
        for i in tqdm(range(cfg.frames), desc="recon synth", unit="frame", disable=not progress):
            hit = renderer.cast(self.poses[i])
            rad = optical_blur(renderer.radiance(hit, lighting, ref))
            if lighting.falloff:
                ideal = exposure_for(median_level(rad, hit.valid))
                if exposure is None:
                    exposure = ideal
                elif lighting.auto_exposure:
                    # auto-exposure: corrects part of the previous frame's error (lag), plus jitter
                    exposure *= (target / exposure) ** AE_RATE * float(np.exp(AE_JITTER * ae_rng.standard_normal()))
                target = ideal
            left = sensor(tone_map(rad, exposure), lighting, np.random.default_rng([int(cfg.seed), i, 0, 0x5E]),
                          hit.valid)
            right = None
            if right_view:  # the same sensor settings, its own noise
                hit_r = renderer.cast(self.poses[i] @ T_cam_right)
                right = sensor(tone_map(optical_blur(renderer.radiance(hit_r, lighting, ref)), exposure), lighting,
                               np.random.default_rng([int(cfg.seed), i, 1, 0x5E]), hit_r.valid)
            yield RenderedFrame(i, left, right, hit, self.poses[i])


def generate(cfg: SynthConfig, out_dir: str | os.PathLike, progress: bool = True, overwrite: bool = False) -> Path:
    """Render and write a synthetic sequence into ``out_dir``; returns ``out_dir`` as a Path.

    Everything is written into a temporary folder next to ``out_dir`` that is renamed at the
    end, so an interrupted run leaves nothing half-written. An existing non-empty ``out_dir``
    is an error unless ``overwrite``.
    """
    from recon.geometry import invert_transform_np
    from recon.synth.trajectory import motion_per_frame
    from recon.synth.writer import WRITERS, write_calibration, write_mesh_ply

    cfg.validate()
    out_dir = Path(out_dir)
    _prepare_destination(out_dir, overwrite)
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out_dir.name}.tmp-", dir=out_dir.parent))
    try:
        K = cfg.K
        writer_cls = WRITERS[cfg.layout]
        synthetic = SyntheticScene(cfg)
        mesh, poses = synthetic.mesh, synthetic.poses
        writer = writer_cls(tmp, K, STEREO_BASELINE_MM, cfg.width, cfg.height)
        depth_min, depth_max, depth_medians, valid_fraction = np.inf, 0.0, [], []
        try:
            for fr in synthetic.frames(progress=progress, right_view=writer_cls.needs_right_view):
                hit = fr.hit
                writer.write(fr.index, fr.left, fr.right, hit.points, invert_transform_np(fr.T_first_cam))
                d = hit.depth[hit.valid]
                if d.size:
                    depth_min, depth_max = min(depth_min, float(d.min())), max(depth_max, float(d.max()))
                    depth_medians.append(float(np.median(d)))
                valid_fraction.append(float(hit.valid.mean()))
        finally:
            writer.close()
        write_calibration(tmp / "endoscope_calibration.yaml", K, STEREO_BASELINE_MM)
        write_mesh_ply(tmp / "gt_mesh.ply", mesh)
        trans, rot = motion_per_frame(poses)
        meta = {"generator": "recon.synth", "version": GENERATOR_VERSION, "scene": cfg.scene,
                "lighting": cfg.lighting, "seed": int(cfg.seed), "frames": int(cfg.frames),
                "width": int(cfg.width), "height": int(cfg.height), "K": K.tolist(), "layout": cfg.layout,
                "units": "mm", "world_frame": "first left camera (OpenCV axes)",
                "stereo_baseline_mm": STEREO_BASELINE_MM,
                "right_view": ("rendered from the left camera moved +4 mm along its x axis"
                               if writer_cls.needs_right_view else "not written"),
                "depth_mm": {"min": depth_min if np.isfinite(depth_min) else 0.0,
                             "median_of_frame_medians": float(np.median(depth_medians)) if depth_medians else 0.0,
                             "max": depth_max},
                "valid_fraction_min": float(min(valid_fraction)),
                "translation_mm_per_frame": _stats(trans), "rotation_deg_per_frame": _stats(rot),
                "config": asdict(cfg)}
        (tmp / "sequence.json").write_text(json.dumps(meta, indent=2) + "\n")
        _move_into_place(tmp, out_dir)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return out_dir
