"""Stereo depth and the stereo metric scale (issue 11, item 3: the ``stereo`` scale mode).

Checked against independent geometry: a textured plane seen by a rig whose right view is the
plane-induced homography ``K_R (R + T n^T / d) K_L^-1`` of the left view (closed form, with
rotation, distortion, mirrored and vertical rigs), and the synthetic download layout's exact GT
depth (its right view is rendered from the left camera moved +4 mm along x).
"""

from __future__ import annotations

import hashlib
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from recon.data.scared import ScaredDownloadSequence, ScaredSequence
from recon.errors import ReconError
from recon.stereo import StereoRig, default_stereo_frames, estimate_stereo_scale, stereo_depth, stereo_scale
from recon.synth import SynthConfig, generate

W, H = 320, 256
K = np.array([[250.0, 0, 158.0], [0, 252.0, 129.0], [0, 0, 1]])


# ----------------------------------------------------------------------------- closed form: a plane
def _texture(seed=0) -> np.ndarray:
    """(H, W) float32 in [0.1, 0.9]: blurred noise at two scales (no repetitive pattern)."""
    rng = np.random.default_rng(seed)
    fine = cv2.GaussianBlur(rng.random((H, W)).astype(np.float32), (0, 0), 1.2)
    coarse = cv2.resize(rng.random((H // 8, W // 8)).astype(np.float32), (W, H), interpolation=cv2.INTER_CUBIC)
    t = 0.6 * (fine - fine.mean()) / fine.std() + 0.4 * (coarse - coarse.mean()) / coarse.std()
    return np.clip(0.5 + 0.15 * t, 0.1, 0.9).astype(np.float32)


def _distort(undistorted: np.ndarray, K_: np.ndarray, D: np.ndarray) -> np.ndarray:
    """The raw image a camera with distortion D records of the pinhole image ``undistorted``."""
    if not np.any(D):
        return undistorted
    u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    raw_px = np.stack([u, v], -1).reshape(-1, 1, 2)
    ideal = cv2.undistortPoints(raw_px, K_, D, P=K_).reshape(H, W, 2).astype(np.float32)
    return cv2.remap(undistorted, ideal[..., 0], ideal[..., 1], cv2.INTER_LINEAR)


def _plane_pair(R, T, n, d0, D_left=np.zeros(5), D_right=np.zeros(5)):
    """A raw stereo pair of the plane n . X = d0 (left camera frame, mm) and its exact left depth."""
    tex = _texture()
    Hm = K @ (R + np.outer(T, n) / d0) @ np.linalg.inv(K)  # left pixel -> right pixel on the plane
    right = cv2.warpPerspective(tex, Hm, (W, H), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
    u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    rays = np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K).T
    depth = d0 / (rays @ n)
    rgb = lambda g: np.repeat(g[..., None], 3, axis=2)  # noqa: E731
    return rgb(_distort(tex, K, D_left)), rgb(_distort(right, K, D_right)), depth


RIGS = {
    # name: (R, T): X_right = R X_left + T
    "parallel": (np.eye(3), np.array([-4.5, 0.0, 0.0])),
    "rotated": (Rotation.from_euler("xyz", [2.0, -4.0, 3.0], degrees=True).as_matrix(), np.array([-4.2, 0.3, 0.2])),
    "mirrored": (np.eye(3), np.array([4.5, 0.0, 0.0])),  # the second camera sits at -x
    "vertical": (np.eye(3), np.array([0.0, -4.5, 0.0])),  # the second camera sits below
}


@pytest.mark.parametrize("name", list(RIGS))
def test_plane_depth_closed_form(name):
    R, T = RIGS[name]
    distorted = name == "rotated"
    D_l = np.array([-0.12, 0.05, 0.001, -0.0008, 0.0]) if distorted else np.zeros(5)
    D_r = np.array([-0.10, 0.03, -0.0005, 0.001, 0.0]) if distorted else np.zeros(5)
    n = np.array([0.25, -0.1, 1.0])
    n /= np.linalg.norm(n)
    left, right, gt = _plane_pair(R, T, n, 60.0, D_l, D_r)
    rig = StereoRig(K, D_l, K, D_r, R, T, W, H)
    depth = stereo_depth(left, right, rig)
    assert depth.shape == (H, W) and depth.dtype == np.float32
    valid = depth > 0
    # the rotated rig's rectification (alpha 0) crops to the views' common valid area
    assert valid.mean() > (0.45 if name == "rotated" else 0.65), valid.mean()
    rel = np.abs(depth[valid] - gt[valid]) / gt[valid]
    # ~0.05 px disparity noise at ~19 px: measured medians 0.2-0.3 %
    assert np.median(rel) < 0.008, np.median(rel)
    assert np.percentile(rel, 95) < 0.05, np.percentile(rel, 95)


def test_plane_depth_at_another_output_camera():
    """Sampled directly in a resized pinhole frame (what the networks see), same geometry."""
    R, T = RIGS["rotated"]
    n = np.array([-0.2, 0.15, 1.0])
    n /= np.linalg.norm(n)
    left, right, _ = _plane_pair(R, T, n, 70.0)
    rig = StereoRig(K, None, K, None, R, T, W, H)
    K_half = np.diag([0.5, 0.5, 1.0]) @ K
    depth = stereo_depth(left, right, rig, K_out=K_half, out_size=(W // 2, H // 2))
    assert depth.shape == (H // 2, W // 2)
    u, v = np.meshgrid(np.arange(W // 2, dtype=np.float64), np.arange(H // 2, dtype=np.float64))
    gt = 70.0 / (np.stack([u, v, np.ones_like(u)], -1) @ np.linalg.inv(K_half).T @ n)
    valid = depth > 0
    assert valid.mean() > 0.45
    assert np.median(np.abs(depth[valid] - gt[valid]) / gt[valid]) < 0.01


@pytest.mark.parametrize("disparity", [14.2, 14.4, 14.6, 14.8])
def test_fronto_parallel_plane_pixel_locking_is_reduced(disparity):
    """One constant disparity is where SGBM's sub-pixel bias toward integers shows. Measured on
    this plane over fractions 0.1-0.9: one SGBM run up to 0.28 px off, the mean of the two runs
    with the right view moved by +-0.25 px up to 0.14 px."""
    R, T = RIGS["parallel"]
    rig = StereoRig(K, None, K, None, R, T, W, H)
    z = 252.0 * 4.5 / disparity  # the rectified focal length is max(fx, fy) = 252 here
    left, right, _ = _plane_pair(R, T, np.array([0.0, 0.0, 1.0]), z)
    depth = stereo_depth(left, right, rig)
    valid = depth > 0
    assert valid.mean() > 0.65
    err_px = disparity * (z / np.median(depth[valid]) - 1)
    assert abs(err_px) < 0.16, err_px


def test_rig_scaled_and_baseline():
    R, T = RIGS["rotated"]
    rig = StereoRig(K, np.zeros(5), K, np.zeros(5), R, T, W, H)
    half = rig.scaled(W // 2, H // 2)
    np.testing.assert_allclose(half.K_left, [[125.0, 0, 79.0], [0, 126.0, 64.5], [0, 0, 1]])
    assert half.size == (160, 128) and half.baseline_mm == pytest.approx(np.sqrt(4.2**2 + 0.3**2 + 0.2**2))
    np.testing.assert_array_equal(half.R, R)


# ----------------------------------------------------------------------------- synthetic SCARED download
C = 317.0  # the "network unit": network depth = GT / C, so the right factor is C


@pytest.fixture(scope="module")
def download(tmp_path_factory) -> Path:
    return generate(SynthConfig(frames=6, width=W, height=H, seed=5, layout="scared-download"),
                    tmp_path_factory.mktemp("stereo") / "dl", progress=False)


def test_synthetic_calibration_describes_the_rendered_rig(download):
    fs = cv2.FileStorage(str(download / "endoscope_calibration.yaml"), cv2.FILE_STORAGE_READ)
    m = {k: fs.getNode(k).mat() for k in ("M1", "D1", "M2", "D2", "R", "T")}
    fs.release()
    K_synth = np.array([[0.82 * W, 0, 0.5 * W], [0, 1.02 * H, 0.5 * H], [0, 0, 1]])
    np.testing.assert_allclose(m["M1"], K_synth)
    np.testing.assert_allclose(m["M2"], K_synth)
    assert not np.any(m["D1"]) and not np.any(m["D2"])
    # the right camera's centre in the left frame is -R^T T: +4 mm along x
    np.testing.assert_allclose(-m["R"].T @ m["T"].ravel(), [4.0, 0.0, 0.0])


def test_stereo_depth_matches_synthetic_gt(download):
    seq = ScaredDownloadSequence(download)
    rig = seq.stereo_rig()
    assert rig is not None and rig.baseline_mm == pytest.approx(4.0)
    ratios = []
    for i in (0, 3, 5):
        depth = stereo_depth(seq._load_image(i), seq._load_right_image(i), rig)
        gt = seq._load_depth(i)
        valid = (depth > 0) & (gt > 0)
        assert valid.mean() > 0.5, valid.mean()
        rel = np.abs(depth[valid] - gt[valid]) / gt[valid]
        # mp4v-compressed views, 9-27 px disparities: measured median 1.7-2.0 %
        assert np.median(rel) < 0.04, (i, np.median(rel))
        ratios.append(np.median(depth[valid] / gt[valid]))
    assert abs(np.median(ratios) - 1) < 0.01, ratios  # unbiased: measured 0.997-0.999


def test_stereo_scale_recovers_known_factor(download):
    seq = ScaredDownloadSequence(download)
    rig = seq.stereo_rig()
    pairs = [(seq._load_depth(i) / C, stereo_depth(seq._load_image(i), seq._load_right_image(i), rig))
             for i in range(4)]
    s = stereo_scale(pairs)
    assert abs(s.factor / C - 1) < 0.03, s
    assert s.frames == (0, 1, 2, 3) and len(s.per_frame) == 4 and s.skipped == ()
    assert 0 <= s.spread < 0.02 and 0.5 < s.valid_fraction <= 1
    # network depth at another resolution is resized to the stereo map's
    small = [(cv2.resize(net, (W // 2, H // 2), interpolation=cv2.INTER_NEAREST), st) for net, st in pairs]
    assert abs(stereo_scale(small).factor / C - 1) < 0.03


def _gt_lookup(seq, size):
    """depth_fn returning GT / C for whichever frame's image it is given (keyed by its bytes)."""
    table = {}
    for i in range(len(seq)):
        fr = seq.frame(i, size=size)
        table[hashlib.sha1(fr.image.tobytes()).hexdigest()] = fr.depth / C
    return lambda image: table[hashlib.sha1(np.ascontiguousarray(image).tobytes()).hexdigest()]


@pytest.mark.parametrize("size, max_width", [((W, H), 640), ((160, 128), 160)])
def test_estimate_stereo_scale_on_download_layout(download, size, max_width):
    seq = ScaredDownloadSequence(download)
    s = estimate_stereo_scale(seq, _gt_lookup(seq, size), size, max_frames=3, max_width=max_width)
    assert s.frames == (0, 2, 5)  # spread over the 6 frames (0, 2.5 -> 2, 5)
    assert abs(s.factor / C - 1) < 0.03, s
    assert s.to_dict()["factor"] == s.factor


def test_extracted_layout_right_view(download, tmp_path):
    """image_03/data next to image_02/data (written here from the video's two halves)."""
    root = tmp_path / "keyframe1"
    shutil.copy(download / "endoscope_calibration.yaml", root.mkdir() or root / "endoscope_calibration.yaml")
    cap = cv2.VideoCapture(str(download / "data" / "rgb.mp4"))
    for side in ("image_02", "image_03"):
        (root / side / "data").mkdir(parents=True)
    for i in range(3):
        ok, frame = cap.read()
        assert ok
        cv2.imwrite(str(root / "image_02/data" / f"{i + 1:010d}.png"), frame[:H])
        cv2.imwrite(str(root / "image_03/data" / f"{i + 1:010d}.png"), frame[H:])
    cap.release()
    seq = ScaredSequence(root)
    rig = seq.stereo_rig()
    assert rig is not None and rig.size == (W, H)
    right = seq._load_right_image(1)
    expected = cv2.imread(str(root / "image_03/data/0000000002.png"))[..., ::-1] / 255.0
    np.testing.assert_allclose(right, expected, atol=1e-6)
    gt = ScaredDownloadSequence(download)._load_depth(1)
    depth = stereo_depth(seq._load_image(1), right, rig)
    valid = (depth > 0) & (gt > 0)
    assert valid.mean() > 0.5 and abs(np.median(depth[valid] / gt[valid]) - 1) < 0.01
    assert ScaredSequence(root, side="r").stereo_rig() is None  # the right side has no right view
    (root / "image_03/data/0000000003.png").unlink()
    with pytest.raises(ReconError, match="0000000003.png: right frame missing"):
        seq._load_right_image(2)
    shutil.rmtree(root / "image_03")
    assert ScaredSequence(root).stereo_rig() is None and ScaredSequence(root)._load_right_image(0) is None


# ----------------------------------------------------------------------------- bad input
def test_sequence_without_stereo_names_the_sequence(tmp_path):
    seq_dir = generate(SynthConfig(frames=2, width=64, height=48), tmp_path / "mono", progress=False)
    seq = ScaredSequence(seq_dir)
    assert seq.stereo_rig() is None
    with pytest.raises(ReconError, match=r"^mono: no stereo view .*fixed scale"):
        estimate_stereo_scale(seq, lambda im: np.ones(im.shape[:2]), (64, 48))


def test_calibration_without_extrinsics_has_no_rig(download, tmp_path):
    root = tmp_path / "kf"
    shutil.copytree(download, root)
    fs = cv2.FileStorage(str(root / "endoscope_calibration.yaml"), cv2.FILE_STORAGE_WRITE)
    fs.write("M1", np.array([[262.4, 0, 160], [0, 261.12, 128], [0, 0, 1.0]]))
    fs.release()
    assert ScaredDownloadSequence(root).stereo_rig() is None
    assert ScaredDownloadSequence(download, side="r").stereo_rig() is None


def test_estimate_frames_out_of_range(download):
    seq = ScaredDownloadSequence(download)
    with pytest.raises(ReconError, match=r"stereo frames \[6\] out of range \(0-5\)"):
        estimate_stereo_scale(seq, lambda im: np.ones(im.shape[:2]), (W, H), frames=[0, 6])


@pytest.mark.parametrize("change, needle", [
    ({"R": np.diag([1.0, 1.0, 2.0])}, "R is not a rotation"),
    ({"R": np.diag([1.0, 1.0, -1.0])}, "R is not a rotation"),
    ({"T": np.zeros(3)}, "T is zero"),
    ({"T": [1.0, 2.0]}, "T must hold 3 numbers"),
    ({"K_left": np.diag([-250.0, 250.0, 1.0])}, "K_left is not a pinhole matrix"),
    ({"K_right": np.full((3, 3), np.nan)}, "K_right has NaN/inf"),
    ({"D_left": np.zeros(3)}, "D_left must be 4, 5, 8, 12 or 14"),
    ({"width": 0}, "image size 0x256"),
])
def test_bad_rig(change, needle):
    kw = dict(K_left=K, D_left=np.zeros(5), K_right=K, D_right=np.zeros(5), R=np.eye(3), T=[-4.0, 0, 0],
              width=W, height=H, source="calib.yaml")
    kw.update(change)
    with pytest.raises(ReconError, match=f"^calib.yaml: {needle}"):
        StereoRig(**kw)


def test_bad_images_and_empty_scale():
    rig = StereoRig(K, None, K, None, np.eye(3), [-4.0, 0, 0], W, H)
    img = np.zeros((H, W, 3), np.float32)
    with pytest.raises(ReconError, match="left image is 160x128 but the rig is for 320x256; .*rig.scaled"):
        stereo_depth(np.zeros((128, 160, 3), np.float32), img, rig)
    with pytest.raises(ReconError, match=r"right image: expected \(H, W, 3\) RGB"):
        stereo_depth(img, np.zeros((H, W), np.float32), rig)
    # a featureless pair gives no stereo depth, so no factor: one line naming the source
    blank = stereo_depth(img + 0.5, img + 0.5, rig)
    assert not blank.any()
    with pytest.raises(ReconError, match=r"^seqX: no frame has enough pixels .*frames \[0\]"):
        stereo_scale([(np.ones((H, W)), blank)], source="seqX")
    with pytest.raises(ReconError, match="no frame has enough pixels"):
        stereo_scale([])


def test_default_frames():
    assert default_stereo_frames(100, 5) == [0, 25, 50, 74, 99]  # round half to even at 24.75 -> 25
    assert default_stereo_frames(3, 5) == [0, 1, 2] and default_stereo_frames(0, 5) == []
