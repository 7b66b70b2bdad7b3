"""The field of view (``recon.fov``, ``--mask``) and the working view (``--fit``, K_working).

The GT of the detector is the mask ``recon synth --fov circle`` renders (``fov_mask.png``, from
the disc's geometry, not from the pixels) and, where present, the real scope mask of the shared
sinus clip. Geometry is checked by back-projecting an analytic plane by hand.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from recon.cli import main

REPO = Path(__file__).resolve().parent.parent
SINUS = REPO.parent / "shared" / "realdata" / "sinus_dev"


def _iou(a: np.ndarray, b: np.ndarray) -> float:  # independent of recon.fov.iou
    return float((a & b).sum() / (a | b).sum())


@pytest.fixture(scope="module")
def circle_clip(tmp_path_factory) -> Path:
    from recon.synth import SynthConfig, generate

    root = tmp_path_factory.mktemp("fov") / "circle"
    generate(SynthConfig(frames=24, width=320, height=256, seed=1, fov="circle"), root, progress=False)
    return root


@pytest.fixture(scope="module")
def plain_clip(tmp_path_factory) -> Path:
    from recon.synth import SynthConfig, generate

    root = tmp_path_factory.mktemp("fov") / "plain"
    generate(SynthConfig(frames=24, width=160, height=128, seed=2), root, progress=False)
    return root


def _frames(root: Path) -> list[Path]:
    return sorted((root / "image_02" / "data").glob("*.png"))


def _images(root: Path) -> np.ndarray:
    return np.stack([cv2.imread(str(p))[..., ::-1].astype(np.float32) / 255 for p in _frames(root)])


# --------------------------------------------------------------------------- detection
def test_detected_circle_matches_the_synthetic_gt(circle_clip):
    from recon.data import open_sequence
    from recon.fov import fov_of_sequence

    fov = fov_of_sequence(open_sequence(str(circle_clip)))
    gt = cv2.imread(str(circle_clip / "fov_mask.png"), cv2.IMREAD_GRAYSCALE) > 0
    assert fov.shape == "circle"
    assert _iou(fov.mask, gt) >= 0.98
    assert 0.3 < fov.masked_share < 0.7


def test_no_border_gives_an_all_valid_mask(plain_clip):
    from recon.data import open_sequence
    from recon.fov import detect_fov, fov_of_sequence

    fov = fov_of_sequence(open_sequence(str(plain_clip)))
    assert fov.shape == "none" and fov.mask.all() and fov.masked_share == 0.0
    # dark but not black scene in a corner (vignetting), no border: still all valid
    images = _images(plain_clip)
    ys, xs = np.mgrid[0:images.shape[1], 0:images.shape[2]]
    dim = 1.0 - 0.8 * np.clip(np.hypot(xs - xs.mean(), ys - ys.mean()) / xs.max(), 0, 1)
    assert detect_fov(images * dim[None, ..., None]).mask.all()


def test_rounded_rectangle_view_is_found():
    rng = np.random.default_rng(0)
    h, w = 180, 320
    base = cv2.resize(rng.uniform(0.2, 1.0, (45, 80, 3)).astype(np.float32), (w + 40, h), cv2.INTER_CUBIC)
    gt = np.zeros((h, w), np.uint8)
    cv2.rectangle(gt, (60, 20), (259, 159), 1, -1)  # a 200x140 rectangle with 25 px rounded corners, by hand
    gt[20:45, 60:85] = gt[20:45, 235:260] = gt[135:160, 60:85] = gt[135:160, 235:260] = 0
    for cx, cy in ((85, 45), (234, 45), (85, 134), (234, 134)):
        cv2.circle(gt, (cx, cy), 25, 1, -1)
    gt = gt.astype(bool)
    frames = np.stack([np.clip(base[:, i:i + w], 0, 1) * gt[..., None] for i in range(0, 40, 2)])
    from recon.fov import detect_fov

    fov = detect_fov(frames)
    assert fov.shape == "rounded-rect" and _iou(fov.mask, gt) >= 0.97


def test_static_text_overlay_is_masked(circle_clip):
    from recon.fov import detect_fov

    images = _images(circle_clip)
    text = np.zeros(images.shape[1:3], np.uint8)
    cv2.putText(text, "12:34 OR-3", (100, 140), cv2.FONT_HERSHEY_SIMPLEX, 0.6, 255, 2)
    on = text > 0
    images[:, on] = 1.0  # burnt-in white text, the same in every frame
    fov = detect_fov(images)
    assert fov.mask[on].mean() == 0.0  # every text pixel masked
    gt = cv2.imread(str(circle_clip / "fov_mask.png"), cv2.IMREAD_GRAYSCALE) > 0
    extra = gt & ~fov.mask & ~on
    assert extra.sum() < 3 * on.sum()  # the overlay's margin only, not the scene
    assert fov.overlay_share > 0


@pytest.mark.skipif(not (SINUS / "undistorted_mask.bmp").is_file(), reason="../shared/realdata absent")
def test_real_scope_mask(tmp_path):
    from recon.data.folder import FolderSequence
    from recon.fov import fov_of_sequence

    seq = FolderSequence(SINUS, intrinsics="677.171,677.171,872.127,471.918", require_intrinsics=True)
    assert len(seq) == 35  # undistorted_mask.bmp / .jpg are not frames
    fov = fov_of_sequence(seq)
    gt = cv2.imread(str(SINUS / "undistorted_mask.bmp"), cv2.IMREAD_GRAYSCALE) > 127
    assert _iou(fov.mask, gt) >= 0.97


def test_mask_images_beside_frames_are_not_frames(tmp_path):
    from recon.data.folder import list_images

    for name in ("0001.png", "0002.png", "mask.png", "undistorted_mask.bmp", "FOV_Mask.jpg"):
        cv2.imwrite(str(tmp_path / name), np.zeros((8, 8, 3), np.uint8))
    assert [p.name for p in list_images(tmp_path)] == ["0001.png", "0002.png"]


# --------------------------------------------------------------------------- masking in a run
def _green_border_clip(circle_clip: Path, out: Path, size: tuple[int, int]) -> Path:
    """A copy of ``circle_clip`` at ``size`` with every pixel outside its GT view pure green."""
    import shutil

    shutil.copytree(circle_clip, out)
    gt = cv2.imread(str(out / "fov_mask.png"), cv2.IMREAD_GRAYSCALE) > 0
    for p in _frames(out):
        img = cv2.imread(str(p))
        img[~gt] = (0, 255, 0)  # BGR green
        cv2.imwrite(str(p), img)
    return out


def _green_vertices(mesh_path: Path) -> int:
    import trimesh

    mesh = trimesh.load(mesh_path, process=False)
    c = np.asarray(mesh.visual.vertex_colors)[:, :3].astype(int)
    return int(((c[:, 1] > 200) & (c[:, 0] < 60) & (c[:, 2] < 60)).sum())


def test_masked_pixels_are_never_fused(circle_clip, tmp_path):
    clip = _green_border_clip(circle_clip, tmp_path / "green", (320, 256))
    base = ["run", "--sequence", str(clip), "--depth-source", "gt", "--pose-source", "gt", "--voxel-size", "1",
            "--no-progress", "--no-recording", "--frames", "8"]
    assert main(base + ["--out", str(tmp_path / "masked"), "--mask", str(clip / "fov_mask.png")]) == 0
    assert main(base + ["--out", str(tmp_path / "unmasked"), "--mask", "none"]) == 0
    assert _green_vertices(tmp_path / "unmasked" / "mesh.ply") > 100  # the test can see green
    assert _green_vertices(tmp_path / "masked" / "mesh.ply") == 0
    depth = np.load(tmp_path / "masked" / "depth.npz")["depth"]
    gt = cv2.imread(str(clip / "fov_mask.png"), cv2.IMREAD_GRAYSCALE) > 0
    assert (depth[:, ~gt] == 0).all() and (depth[:, gt] > 0).mean() > 0.9
    mask_png = cv2.imread(str(tmp_path / "masked" / "mask.png"), cv2.IMREAD_GRAYSCALE) > 0
    np.testing.assert_array_equal(mask_png, gt)
    import json

    s = json.loads((tmp_path / "masked" / "summary.json").read_text())
    assert s["fov"]["mode"] == "file" and abs(s["fov"]["masked_share"] - (1 - gt.mean())) < 1e-6


def test_bad_mask_file_exits_2_with_one_line(circle_clip, tmp_path, capsys):
    bad = tmp_path / "small_mask.png"
    cv2.imwrite(str(bad), np.full((10, 12), 255, np.uint8))
    code = main(["run", "--sequence", str(circle_clip), "--depth-source", "gt", "--pose-source", "gt",
                 "--out", str(tmp_path / "o"), "--mask", str(bad), "--no-progress", "--no-recording"])
    err = capsys.readouterr().err.strip()
    assert code == 2
    assert len(err.splitlines()) == 1 and str(bad) in err and "12x10" in err and "320x256" in err, err
    assert "Traceback" not in err and not (tmp_path / "o" / "mesh.ply").exists()


# --------------------------------------------------------------------------- working view
def test_working_K_is_the_crop_and_an_equal_resize():
    from recon.data.intrinsics import working_view
    from recon.data.types import Intrinsics

    native = Intrinsics(1000.0, 1000.0, 960.0, 540.0, 1920, 1080)
    view = working_view((1920, 1080), (320, 256), None, fit="crop")
    assert view.box == (285, 0, 1350, 1080)  # 1080 x 5/4 = 1350 wide, centred
    K = view.intrinsics(native).K
    # a 3D point projected natively, then moved by the crop and the resize, by hand
    X = np.array([0.3, -0.2, 2.0])
    u, v = 1000 * X[0] / X[2] + 960, 1000 * X[1] / X[2] + 540
    s = 320 / 1350
    uw, vw = (K @ X)[:2] / X[2]
    assert abs(uw - (u - 285) * s) < 1e-9 and abs(vw - v * 256 / 1080) < 1e-9
    assert abs(K[0, 0] / K[1, 1] - 1) < 1e-3  # not squashed (was 55.5 vs 79.0 at 160x128)
    pad = working_view((1920, 1080), (320, 256), None, fit="pad")
    assert pad.box == (0, -228, 1920, 1536) and pad.fit == "pad"
    same = working_view((1280, 1024), (320, 256), None)
    assert same.is_whole_frame and same.fit == "resize"


def _plane_folder(folder: Path, size: tuple[int, int], f: float) -> None:
    """Textured frames with a black-outlined white disc at the centre, square pixels of focal f."""
    folder.mkdir()
    w, h = size
    rng = np.random.default_rng(0)
    for i in range(3):
        img = (rng.uniform(0.2, 0.8, (h, w, 3)) * 255).astype(np.uint8)
        cv2.circle(img, (w // 2, h // 2), h // 4, (255, 255, 255), -1)
        cv2.imwrite(str(folder / f"{i:03d}.png"), img)
    (folder / "intrinsics.txt").write_text(f"{f} 0 {(w - 1) / 2} 0 {f} {(h - 1) / 2} 0 0 1\n")


def _plane_depth(size: tuple[int, int], K: np.ndarray, tilt_deg: float, z0: float = 80.0) -> np.ndarray:
    """(H, W) depth mm of the plane through (0, 0, z0) tilted by ``tilt_deg`` about the camera's y axis."""
    w, h = size
    t = np.deg2rad(tilt_deg)
    n = np.array([np.sin(t), 0.0, np.cos(t)])  # plane normal; n . X = n . (0, 0, z0)
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float64)
    rays = np.stack([(xs - K[0, 2]) / K[0, 0], (ys - K[1, 2]) / K[1, 1], np.ones_like(xs)], -1)
    return (n[2] * z0 / (rays @ n)).astype(np.float32)


@pytest.mark.parametrize("size", [(256, 256), (448, 252)])
def test_square_and_16_9_frames_keep_their_geometry(size, tmp_path):
    from pipelines.run_config import RunConfig
    from pipelines.run_plan import make_plan

    folder = tmp_path / "clip"
    _plane_folder(folder, size, f=0.8 * size[0])
    plan = make_plan(RunConfig(sequence=str(folder), mask="none", device="cpu", precision="fp32", verbose=False,
                               size=(160, 128)))
    # the image is not squashed: the disc stays round in the working image
    img = plan.frame(0, with_depth=False).image
    ys, xs = np.nonzero(img.min(axis=2) > 0.99)
    assert abs((xs.max() - xs.min() + 1) / (ys.max() - ys.min() + 1) - 1) < 0.05
    assert abs(plan.K[0, 0] / plan.K[1, 1] - 1) < 0.01
    # a plane at 30 deg back-projected from the working depth with K_working has the same tilt
    native_K = plan.seq.intrinsics.K
    depth = plan.view.depth(_plane_depth(size, native_K, 30.0))
    h, w = depth.shape
    ys, xs = np.mgrid[0:h, 0:w].astype(np.float64)
    K = plan.K
    pts = np.stack([(xs - K[0, 2]) / K[0, 0] * depth, (ys - K[1, 2]) / K[1, 1] * depth, depth], -1).reshape(-1, 3)
    pts = pts[pts[:, 2] > 0]
    centred = pts - pts.mean(0)
    normal = np.linalg.svd(centred, full_matrices=False)[2][-1]
    angle = np.degrees(np.arccos(abs(normal[2])))
    assert abs(angle - 30.0) < 0.5
    assert np.abs(centred @ normal).max() < 0.5  # flat (mm)


def test_gt_outside_the_view_is_never_evaluated(circle_clip):
    from pipelines.run_config import RunConfig
    from pipelines.run_plan import make_plan

    gt_mask = cv2.imread(str(circle_clip / "fov_mask.png"), cv2.IMREAD_GRAYSCALE) > 0
    plan = make_plan(RunConfig(sequence=str(circle_clip), depth_source="gt", pose_source="gt", verbose=False,
                               mask=str(circle_clip / "fov_mask.png")))
    raw = plan.seq.gt_depth(0)
    assert (raw[~gt_mask] > 0).all()  # the synthetic scene has GT behind the border ...
    native = plan.gt_depth_native(0)
    assert (native[~gt_mask] == 0).all() and (native[gt_mask] == raw[gt_mask]).all()  # ... never evaluated
    assert (plan.frame(0).depth[~plan.mask] == 0).all()


def test_recording_logs_the_mask(circle_clip, tmp_path):
    from rerun.chunk import RrdReader

    out = tmp_path / "rec"
    assert main(["run", "--sequence", str(circle_clip), "--depth-source", "gt", "--pose-source", "gt", "--frames", "3",
                 "--voxel-size", "1", "--no-progress", "--no-eval", "--out", str(out)]) == 0
    paths = {str(p) for p in RrdReader(str(out / "recording.rrd")).store().schema().entity_paths()}
    assert "/world/camera/mask" in paths or "world/camera/mask" in paths, paths


def test_predict_gives_no_depth_outside_the_view(circle_clip, tmp_path):
    from pipelines.run_plan import DEMO_WEIGHTS

    out = tmp_path / "pred"
    assert main(["predict", "--weights", str(DEMO_WEIGHTS), "--input", str(circle_clip), "--out", str(out),
                 "--precision", "fp32", "--no-progress"]) == 0
    disp, depth = np.load(out / "disp.npy"), np.load(out / "depth.npy")
    mask = cv2.imread(str(out / "mask.png"), cv2.IMREAD_GRAYSCALE) > 0
    assert mask.shape == disp.shape[1:] and 0.3 < 1 - mask.mean() < 0.7
    assert (disp[:, ~mask] == 0).all() and (depth[:, ~mask] == 0).all() and (disp[:, mask] > 0).all()
