"""Synthetic endoscopy sequences with exact ground truth (``recon synth``).

``generate(SynthConfig(...), out_dir)`` builds a tissue mesh (``abdomen`` or ``colon``), a
smooth camera trajectory inside it, ray-casts every frame with Open3D and writes a SCARED-style
tree: RGB frames, per-pixel XYZ ground truth (mm, current camera), ``camera-pose`` per frame,
the calibration, ``gt_mesh.ply`` (mm, first camera's frame) and ``sequence.json``.
``generate(..., output_format="video")`` writes only ``clip.mp4`` + ``K.txt`` instead (no GT;
optionally the same frames' tree into ``gt_dir``). ``generate(..., intermediates=True)`` also writes
the GT optical flow, visibility and brightness change of every adjacent frame pair
(``recon.synth.intermediates``).

The world frame of everything written is the first (left) camera's frame. Intrinsics follow
the SCARED normalisation: fx = 0.82 W, fy = 1.02 H, cx = 0.5 W, cy = 0.5 H. The output is
deterministic for a given config (identical PNG bytes for the same seed).
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import tempfile
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Literal, get_args

import numpy as np

from recon.cliargs import option
from recon.errors import ReconError
from recon.io import replace_together, writing
from recon.lock import MARKER, claim_output, output_entries, output_lock, overwrite_option
from recon.synth.fov import apply_fov, fov_geometry, fov_mask, fov_weights, write_fov_mask
from recon.synth.writer import VIDEO_FPS

Scene = Literal["abdomen", "colon"]
LightingName = Literal["constant", "endoscope", "severe", "wet"]
Layout = Literal["scared", "scared-download"]
OutputFormat = Literal["tree", "video"]
FovName = Literal["none", "circle"]
SCENES: tuple[str, ...] = get_args(Scene)
LIGHTING_NAMES: tuple[str, ...] = get_args(LightingName)
LAYOUTS: tuple[str, ...] = get_args(Layout)
FORMATS: tuple[str, ...] = get_args(OutputFormat)
FOVS: tuple[str, ...] = get_args(FovName)
FOV_MASK_FILE = "fov_mask.png"  # the GT field of view (255 = fully visible), beside the frames
GENERATOR_VERSION = 2  # 2: anti-aliased texture and a lens blur
STEREO_BASELINE_MM = 4.0  # right camera of the download layout: left camera moved +4 mm along x
MIN_SIZE, MAX_SIZE = 32, 4096


@dataclass
class SynthConfig:
    """What to generate."""

    scene: Scene = "abdomen"  # abdomen: tissue surface seen from 40-110 mm; colon: tube traversed from inside
    lighting: LightingName = "endoscope"  # constant | endoscope | severe | wet (see recon.synth.render)
    frames: int = 60  # number of frames
    width: int = 320  # image width in pixels (even, 32-4096)
    height: int = 256  # image height in pixels (even, 32-4096)
    seed: int = 0  # scene, texture, trajectory and noise seed (>= 0)
    layout: Layout = "scared"  # scared: extracted PNG/TIFF/JSON tree; scared-download: video + archives
    fov: FovName = "none"  # none: the whole image sees the scene; circle: a scope's dark border (recon.synth.fov)

    def validate(self) -> "SynthConfig":
        """Raise ReconError (one line, naming the value and the fix) for invalid fields."""
        for name, value, choices in (("scene", self.scene, SCENES), ("lighting", self.lighting, LIGHTING_NAMES),
                                     ("layout", self.layout, LAYOUTS), ("fov", self.fov, FOVS)):
            if value not in choices:
                raise ReconError(f"--{name} {value!r}: unknown {name}; choose one of {', '.join(choices)}")
        for name, value in (("width", self.width), ("height", self.height)):
            if not isinstance(value, (int, np.integer)) or not MIN_SIZE <= value <= MAX_SIZE or value % 2:
                raise ReconError(f"--size: {name} {value!r} is invalid; width and height must be even integers "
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


def parse_synth_size(text: str) -> tuple[int, int]:
    """``"320x256"`` -> ``(320, 256)`` (``recon.config.parse_size``, the one WxH parser), then the
    generator's range (``SynthConfig.validate``); ReconError for anything else."""
    from recon.config import parse_size as parse_wxh

    w, h = parse_wxh(text)
    SynthConfig(width=w, height=h).validate()
    return w, h


@dataclass
class SynthOptions:
    """``recon synth``'s settings; each field declares its flag (``recon.cliargs``). Names are
    checked by ``SynthConfig.validate`` (one line naming the value), not by the parser."""

    out: str = option(help="output folder (see --overwrite; it applies to --gt-dir too)", metavar="DIR")
    scene: str = option("abdomen", "abdomen: tissue surface with folds seen from 40-110 mm; colon: tube with haustral "
                        "folds traversed from inside", metavar="{" + ",".join(SCENES) + "}")
    lighting: str = option("endoscope", "constant: albedo only, brightness constancy holds exactly; endoscope: light "
                           "at the camera with inverse-square falloff, Lambert + specular, vignetting; severe: plus "
                           "auto-exposure changes, stronger speculars and interreflection-like ambient light; wet: as "
                           "severe with a water film's sharp, saturating glints that flow over the tissue",
                           metavar="{" + ",".join(LIGHTING_NAMES) + "}")
    frames: int = option(60, "number of frames")
    size: str = option("320x256", "image size in pixels (even, 32-4096)", metavar="WxH")
    seed: int = option(0, "seed of scene, texture, trajectory and noise")
    layout: str = option("scared", "scared: extracted PNG/TIFF/JSON tree (image_02/data/...); scared-download: "
                         "data/rgb.mp4 (left over right view) with frame_data.tar.gz and scene_points.tar.gz",
                         metavar="{" + ",".join(LAYOUTS) + "}")
    output_format: str = option("tree", "tree: the SCARED tree of --layout with all GT; video: only --out/clip.mp4 "
                                "(left view, mp4v, 25 fps) and --out/K.txt (3x3 intrinsics at the video's size), no GT",
                                flag="format", metavar="{" + ",".join(FORMATS) + "}")
    gt_dir: str | None = option(None, "with --format video: also write the same frames' SCARED tree (--layout, all "
                                "GT) into DIR, outside --out, for evaluating against the hidden GT", metavar="DIR")
    fov: FovName = option("none", "none: the whole image sees the scene; circle: a scope's field of view, a disc "
                          "with a soft edge, extra vignetting and a dark border, its GT mask written as fov_mask.png "
                          "beside the tree / clip (255 = inside)")
    intermediates: bool = option(False, "also write the GT optical flow, visibility mask and brightness change of "
                                 "every adjacent frame pair, both directions, into the tree's intermediates/ folder "
                                 "(pair_TTTTTT_SSSSSS.npz; data/README.md; read with recon.synth.intermediates)")
    overwrite: bool = overwrite_option()
    progress: bool = option(True, "show a progress bar (drawn only when stderr is a terminal)")

    def synth_config(self) -> SynthConfig:
        """The generator's ``SynthConfig`` (validated: ReconError naming a bad value)."""
        width, height = parse_synth_size(self.size)
        return SynthConfig(scene=self.scene, lighting=self.lighting, frames=self.frames, width=width, height=height,
                           seed=self.seed, layout=self.layout, fov=self.fov).validate()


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


def _claim(d: Path, out_dir: Path, overwrite: bool):
    """The overwrite policy (``recon.lock.claim_output``) for destination ``d``: the whole folder
    is replaced, so one holding anything but an earlier ``recon synth`` output needs ``overwrite``."""
    return claim_output(d, "recon synth", overwrite, flag="--out" if d == out_dir else "--gt-dir",
                        legacy=("sequence.json",))


def _move_into_place(tmps: dict[Path, Path]) -> None:
    """Rename each finished temporary folder onto its destination (``{destination: tmp}``), all
    or none: a destination that exists (--overwrite) is replaced, and kept if a rename fails."""
    with writing(next(iter(tmps)), "moving the sequence into place"):
        replace_together([(tmp, d) for d, tmp in tmps.items()])


def _stats(values: np.ndarray) -> dict:
    if values.size == 0:
        return {"min": 0.0, "median": 0.0, "max": 0.0}
    return {"min": float(values.min()), "median": float(np.median(values)), "max": float(values.max())}


# --------------------------------------------------------------------------- generation
@dataclass
class RenderedFrame:
    """One rendered frame. left/right: (H, W, 3) uint8 RGB (right only when asked for);
    hit: the left view's ray cast (depth, camera-frame points, valid mask);
    T_first_cam: (4, 4) camera-to-first-camera, mm. Only with ``frames(layers=True)`` (for
    ``recon.synth.intermediates``): radiance (H, W, 3) float32, the left view's linear radiance
    after the lens blur (what ``tone_map`` gets); specular (H, W) float32, its direct specular
    part; exposure, the ``tone_map`` exposure (None under constant lighting)."""

    index: int
    left: np.ndarray
    right: np.ndarray | None
    hit: object
    T_first_cam: np.ndarray
    radiance: np.ndarray | None = None
    specular: np.ndarray | None = None
    exposure: float | None = None


class SyntheticScene:
    """A config's mesh and trajectory, both in the first camera's frame, and their rendering.

    ``mesh``: ``recon.synth.scene.Mesh`` (float32-exact vertices, mm); ``poses``: (N, 4, 4)
    T_first_cam. ``frames()`` renders them one by one without writing anything.
    """

    def __init__(self, cfg: SynthConfig):
        self.cfg = cfg.validate()
        self.mesh, self.poses = to_first_camera(*build_world(cfg))

    def frames(self, progress: bool = False, right_view: bool = False,
               layers: bool = False) -> Iterator[RenderedFrame]:
        """Render the frames in order; ``layers`` also returns each left view's radiance layers
        (``RenderedFrame.radiance``/``specular``/``exposure``; the images are the same either way)."""
        from recon.progress import progress_bar
        from recon.synth.render import (
            AE_JITTER,
            AE_RATE,
            LIGHTINGS,
            Renderer,
            exposure_for,
            median_level,
            optical_blur,
            sensor,
            tone_map,
        )
        from recon.synth.texture import PALETTES, SolidTexture

        cfg = self.cfg
        renderer = Renderer(self.mesh, SolidTexture(cfg.seed, PALETTES[cfg.scene]), cfg.K, cfg.width, cfg.height,
                            relief_seed=cfg.seed)
        lighting = LIGHTINGS[cfg.lighting]
        ref = SCENE_DEFAULTS[cfg.scene]["ref_distance"]
        T_cam_right = np.eye(4)
        T_cam_right[0, 3] = STEREO_BASELINE_MM
        fov_gain = None if cfg.fov == "none" else fov_weights(cfg.fov, cfg.width, cfg.height)
        exposure = None  # None under constant lighting; else set from frame 0
        target = None
        ae_rng = np.random.default_rng([int(cfg.seed), 0xAE])
        for i in progress_bar(range(cfg.frames), enabled=progress, desc="recon synth", unit="frame"):
            hit = renderer.cast(self.poses[i])
            rad = optical_blur(renderer.radiance(hit, lighting, ref, i))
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
            if fov_gain is not None:
                left = apply_fov(left, fov_gain)
            right = None
            if right_view:  # the same sensor settings, its own noise
                hit_r = renderer.cast(self.poses[i] @ T_cam_right)
                right = sensor(tone_map(optical_blur(renderer.radiance(hit_r, lighting, ref, i)), exposure), lighting,
                               np.random.default_rng([int(cfg.seed), i, 1, 0x5E]), hit_r.valid)
                right = apply_fov(right, fov_gain) if fov_gain is not None else right
            if not layers:
                yield RenderedFrame(i, left, right, hit, self.poses[i])
                continue
            spec = optical_blur(renderer.specular_radiance(hit, lighting, ref, i))
            yield RenderedFrame(i, left, right, hit, self.poses[i], rad, spec, exposure)


@dataclass
class _DepthStats:
    """Running GT statistics of the written frames (for ``sequence.json``)."""

    depth_min: float = np.inf
    depth_max: float = 0.0
    depth_medians: list[float] = field(default_factory=list)
    valid_fraction: list[float] = field(default_factory=list)

    def add(self, hit) -> None:
        d = hit.depth[hit.valid]
        if d.size:
            self.depth_min, self.depth_max = min(self.depth_min, float(d.min())), max(self.depth_max, float(d.max()))
            self.depth_medians.append(float(np.median(d)))
        self.valid_fraction.append(float(hit.valid.mean()))


def _write_tree_files(root: Path, cfg: SynthConfig, synthetic: SyntheticScene, stats: _DepthStats,
                      right_view: bool, intermediates: dict | None = None) -> None:
    """Calibration, ``gt_mesh.ply`` and ``sequence.json`` of a SCARED tree (after its frames)."""
    from recon.synth.trajectory import motion_per_frame
    from recon.synth.writer import write_calibration, write_mesh_ply

    K = cfg.K
    write_calibration(root / "endoscope_calibration.yaml", K, STEREO_BASELINE_MM)
    write_mesh_ply(root / "gt_mesh.ply", synthetic.mesh)
    trans, rot = motion_per_frame(synthetic.poses)
    meta = {"generator": "recon.synth", "version": GENERATOR_VERSION, "fps": VIDEO_FPS, "scene": cfg.scene,
            "lighting": cfg.lighting, "seed": int(cfg.seed), "frames": int(cfg.frames),
            "width": int(cfg.width), "height": int(cfg.height), "K": K.tolist(), "layout": cfg.layout,
            "units": "mm", "world_frame": "first left camera (OpenCV axes)",
            "stereo_baseline_mm": STEREO_BASELINE_MM,
            "right_view": ("rendered from the left camera moved +4 mm along its x axis"
                           if right_view else "not written"),
            "depth_mm": {"min": stats.depth_min if np.isfinite(stats.depth_min) else 0.0,
                         "median_of_frame_medians": float(np.median(stats.depth_medians))
                         if stats.depth_medians else 0.0,
                         "max": stats.depth_max},
            "valid_fraction_min": float(min(stats.valid_fraction)),
            "translation_mm_per_frame": _stats(trans), "rotation_deg_per_frame": _stats(rot),
            "config": _config_dict(cfg)}
    if cfg.fov != "none":
        meta["fov"] = {"shape": cfg.fov, "mask": FOV_MASK_FILE, **fov_geometry(cfg.width, cfg.height)}
    if intermediates is not None:  # only then: the default sequence.json stays byte-identical
        meta["intermediates"] = intermediates
    with writing(root / "sequence.json", "the sequence description"):
        (root / "sequence.json").write_text(json.dumps(meta, indent=2) + "\n")


def _config_dict(cfg: SynthConfig) -> dict:
    """``asdict(cfg)`` without the fields at values older generators had no field for (``fov``
    none), so sequence.json of such configs stays byte-identical."""
    d = asdict(cfg)
    if d.get("fov") == "none":
        d.pop("fov")
    return d


def _destinations(out_dir: Path, output_format: str, gt_dir) -> tuple[Path | None, Path | None]:
    """(video folder or None, SCARED tree folder or None) after checking the format and --gt-dir."""
    if output_format not in FORMATS:
        raise ReconError(f"--format {output_format!r}: unknown format; choose one of {', '.join(FORMATS)}")
    if output_format == "tree":
        if gt_dir is not None:
            raise ReconError(f"--gt-dir {gt_dir}: only with --format video (the tree format writes its GT into --out)")
        return None, out_dir
    if gt_dir is None:
        return out_dir, None
    gt_dir = Path(gt_dir)
    a, b = out_dir.resolve(), gt_dir.resolve()
    if a == b or a in b.parents or b in a.parents:
        raise ReconError(f"--gt-dir {gt_dir}: must lie outside --out {out_dir} (and not contain it): the video "
                         "folder holds only clip.mp4 and K.txt")
    return out_dir, gt_dir


def generate(cfg: SynthConfig, out_dir: str | os.PathLike, progress: bool = True, overwrite: bool = False,
             output_format: OutputFormat = "tree", gt_dir: str | os.PathLike | None = None,
             intermediates: bool = False, say: Callable[[str], None] | None = None) -> Path:
    """Render and write a synthetic sequence into ``out_dir``; returns ``out_dir`` as a Path.

    output_format ``tree``: the SCARED tree of ``cfg.layout`` with all GT. ``video``: only
    ``clip.mp4`` (the left view, mp4v at ``VIDEO_FPS``) and ``K.txt`` (3x3 at its resolution),
    the input a user without GT holds; with ``gt_dir``, the same frames' SCARED tree (of
    ``cfg.layout``) is written there too, for evaluating against the hidden GT.

    ``intermediates``: the tree also gets ``intermediates/pair_%06d_%06d.npz``, the GT optical
    flow, visibility and brightness change of every adjacent frame pair in both directions
    (``recon.synth.intermediates``; read them with its ``load_pair``). Needs a tree.

    Everything is written into temporary folders next to the destinations that are renamed at
    the end, so an interrupted run leaves nothing half-written. A destination is claimed by the
    overwrite policy (``recon.lock.claim_output``): an earlier ``recon synth`` output is replaced,
    any other non-empty folder is an error unless ``overwrite``; ``say`` gets one line for each
    folder ``overwrite`` replaced. Each folder gets the ``.recon-output`` marker.
    """
    from recon.geometry import invert_transform_np
    from recon.synth.writer import WRITERS, ClipWriter

    cfg.validate()
    out_dir = Path(out_dir)
    video_dir, tree_dir = _destinations(out_dir, output_format, gt_dir)
    if intermediates and tree_dir is None:
        raise ReconError("--intermediates: needs the GT tree; use --format tree, or --gt-dir DIR with --format video")
    dests = [d for d in (video_dir, tree_dir) if d is not None]
    for d in dests:
        _claim(d, out_dir, overwrite)  # refused before anything is written
    locks = [output_lock(d, "recon synth") for d in dests]  # one writer per destination
    tmps: dict[Path, Path] = {}
    try:
        for lock in locks:
            lock.acquire()
        claims = {d: _claim(d, out_dir, overwrite) for d in dests}  # again, locked
        for d in dests:
            with writing(d, "a temporary folder beside it"):
                d.parent.mkdir(parents=True, exist_ok=True)
                tmps[d] = Path(tempfile.mkdtemp(prefix=f".{d.name}.tmp-", dir=d.parent))
        synthetic = SyntheticScene(cfg)
        writers = []
        if video_dir is not None:
            writers.append(ClipWriter(tmps[video_dir], cfg.K, cfg.width, cfg.height))
        if tree_dir is not None:
            writers.append(WRITERS[cfg.layout](tmps[tree_dir], cfg.K, STEREO_BASELINE_MM, cfg.width, cfg.height))
        right_view = any(w.needs_right_view for w in writers)
        stats = _DepthStats()
        pairs = None
        if intermediates:
            from recon.synth.intermediates import PairWriter

            pairs = PairWriter(tmps[tree_dir], cfg.K)
        try:
            for fr in synthetic.frames(progress=progress, right_view=right_view, layers=intermediates):
                camera_pose = invert_transform_np(fr.T_first_cam)
                for w in writers:
                    w.write(fr.index, fr.left, fr.right, fr.hit.points, camera_pose)
                if pairs is not None:
                    pairs.add(fr)
                stats.add(fr.hit)
        except BaseException:
            for w in writers:  # the error to report is the one raised above
                with contextlib.suppress(Exception):
                    w.close()
            raise
        for w in writers:
            w.close()
            w.check()
        if cfg.fov != "none":
            for d in dests:
                with writing(tmps[d] / FOV_MASK_FILE, "the field-of-view mask"):
                    write_fov_mask(tmps[d] / FOV_MASK_FILE, fov_mask(cfg.fov, cfg.width, cfg.height))
        if tree_dir is not None:
            _write_tree_files(tmps[tree_dir], cfg, synthetic, stats, WRITERS[cfg.layout].needs_right_view,
                              pairs.summary() if pairs is not None else None)
        for d in dests:
            with writing(tmps[d] / MARKER, "the output marker"):
                claims[d].mark(output_entries(tmps[d]), into=tmps[d])  # the folder about to replace d
        _move_into_place(tmps)
        for d in dests:
            if say is not None and claims[d].notice():
                say(claims[d].notice())
    finally:
        for tmp in tmps.values():
            if tmp.exists():
                shutil.rmtree(tmp, ignore_errors=True)
        for lock in locks:
            lock.release()
    return out_dir
