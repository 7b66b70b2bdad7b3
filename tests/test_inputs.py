"""Inputs: intrinsics formats, rescaling and its limits, video files, undistortion, bad input.

Expected values are hand-computed from the files written here; the distorted test frames are
made with the forward distortion model written out below in numpy (not with the code under
test), and inverted by a fixed-point iteration whose residual is checked.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from data_fixtures import write_hamlyn, write_scared
from recon.cli import main
from recon.data import detect_layout, open_sequence
from recon.data.intrinsics import parse_intrinsics
from recon.data.types import Intrinsics
from recon.errors import ReconError


def K_of(k: Intrinsics) -> tuple:
    return (k.fx, k.fy, k.cx, k.cy, k.width, k.height)


def write_fs(path: Path, **nodes) -> Path:
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    for name, value in nodes.items():
        fs.write(name, value)
    fs.release()
    return path


# --------------------------------------------------------------------------- intrinsics formats
def test_text_matrix(tmp_path):
    (tmp_path / "K.txt").write_text("100 0 32\n0 110 24\n0 0 1\n")
    k = parse_intrinsics(tmp_path / "K.txt", 64, 48)
    assert K_of(k) == (100, 110, 32, 24, 64, 48) and k.dist is None


def test_opencv_yaml_scared_names_with_distortion(tmp_path):
    p = write_fs(tmp_path / "calib.yaml", M1=np.array([[1000.0, 0, 640], [0, 1010, 512], [0, 0, 1]]),
                 D1=np.array([[-0.3, 0.1, 0.001, -0.002, 0.0]]), width=1280, height=1024)
    k = parse_intrinsics(p, 320, 256)  # stated 1280x1024 -> quartered
    assert K_of(k) == pytest.approx((250, 252.5, 160, 128, 320, 256))
    assert k.dist == pytest.approx((-0.3, 0.1, 0.001, -0.002, 0.0))  # normalised coordinates: unchanged


def test_opencv_calibration_tool_names_xml(tmp_path):
    p = write_fs(tmp_path / "camera.xml", camera_matrix=np.array([[500.0, 0, 319.5], [0, 505, 239.5], [0, 0, 1]]),
                 distortion_coefficients=np.array([0.05, -0.01, 0, 0, 0.002]), image_width=640, image_height=480)
    k = parse_intrinsics(p, 640, 480)
    assert K_of(k) == pytest.approx((500, 505, 319.5, 239.5, 640, 480))
    assert k.dist == pytest.approx((0.05, -0.01, 0, 0, 0.002))


def test_ros_camera_info_yaml(tmp_path):
    (tmp_path / "cam.yaml").write_text(
        "image_width: 640\nimage_height: 480\ncamera_name: endo\n"
        "camera_matrix:\n  rows: 3\n  cols: 3\n  data: [400, 0, 320, 0, 401, 240, 0, 0, 1]\n"
        "distortion_model: plumb_bob\n"
        "distortion_coefficients:\n  rows: 1\n  cols: 5\n  data: [-0.1, 0.01, 0, 0, 0]\n")
    k = parse_intrinsics(tmp_path / "cam.yaml", 320, 240)
    assert K_of(k) == pytest.approx((200, 200.5, 160, 120, 320, 240))
    assert k.dist == pytest.approx((-0.1, 0.01, 0, 0, 0))


def test_json_forms(tmp_path):
    (tmp_path / "a.json").write_text(json.dumps({"fx": 300, "fy": 310, "cx": 200, "cy": 150, "width": 400,
                                                 "height": 300, "dist": [0.1, 0, 0, 0]}))
    k = parse_intrinsics(tmp_path / "a.json", 800, 600)  # doubled
    assert K_of(k) == pytest.approx((600, 620, 400, 300, 800, 600)) and k.dist == (0.1, 0, 0, 0)
    (tmp_path / "b.json").write_text(json.dumps({"K": [[50, 0, 16], [0, 50, 12], [0, 0, 1]]}))
    assert K_of(parse_intrinsics(tmp_path / "b.json", 32, 24)) == (50, 50, 16, 12, 32, 24)
    # all-zero coefficients: a pinhole camera
    (tmp_path / "c.json").write_text(json.dumps({"fx": 1, "fy": 1, "cx": 16, "cy": 12, "dist": [0] * 5}))
    assert parse_intrinsics(tmp_path / "c.json", 32, 24).dist is None


def test_inline(tmp_path):
    assert K_of(parse_intrinsics("100,101,32,24", 64, 48)) == (100, 101, 32, 24, 64, 48)
    k = parse_intrinsics("100, 101, 32, 24, -0.2, 0.05, 0, 0", 64, 48)
    assert k.dist == (-0.2, 0.05, 0, 0)
    with pytest.raises(ReconError, match="need fx,fy,cx,cy"):
        parse_intrinsics("100,101,32", 64, 48)


def test_intrinsics_scaled_and_dict_keep_distortion():
    k = Intrinsics(100, 100, 50, 40, 100, 80, dist=(-0.1, 0.02, 0.003, 0.004, 0.0))
    assert k.scaled(50, 40).dist == k.dist and k.to_dict()["dist"] == [-0.1, 0.02, 0.003, 0.004, 0.0]
    assert k.pinhole.dist is None and k.has_distortion and not k.pinhole.has_distortion
    # mirroring x -> -x: x_d(-x, y) = -x_d(x, y) needs p2 -> -p2 (hand-derived from OpenCV's model)
    assert k.flipped_horizontally().dist == (-0.1, 0.02, 0.003, -0.004, 0.0)


# --------------------------------------------------------------------------- rescaling limits, bad intrinsics
def test_size_mismatch_cannot_be_rescaled(tmp_path):
    (tmp_path / "k.json").write_text(json.dumps({"fx": 300, "fy": 300, "cx": 320, "cy": 240, "width": 640,
                                                 "height": 480}))
    with pytest.raises(ReconError, match=r"k\.json: size mismatch.*640x480.*320x256.*cannot be rescaled"):
        parse_intrinsics(tmp_path / "k.json", 320, 256)
    # within 1 %: 640x480 (1.333) -> 642x480 (1.3375) is rescaled
    assert parse_intrinsics(tmp_path / "k.json", 642, 480).width == 642


def test_missing_keys_and_bad_focal_length_name_the_file(tmp_path):
    (tmp_path / "k.json").write_text(json.dumps({"fx": 300, "fy": 300, "cx": 320}))
    with pytest.raises(ReconError, match=r"k\.json: malformed intrinsics file \(missing cy\)"):
        parse_intrinsics(tmp_path / "k.json", 640, 480)
    p = write_fs(tmp_path / "c.yaml", camera_matrix=np.array([[-5.0, 0, 32], [0, 5, 24], [0, 0, 1]]))
    with pytest.raises(ReconError, match=r"c\.yaml: malformed intrinsics \(focal length fx=-5"):
        parse_intrinsics(p, 64, 48)
    p = write_fs(tmp_path / "d.yaml", D1=np.zeros((1, 5)))
    with pytest.raises(ReconError, match=r"d\.yaml: calibration has no M1 or K1"):
        parse_intrinsics(p, 64, 48)
    p = write_fs(tmp_path / "e.yaml", M1=np.array([[5.0, 0, 32], [0, 5, 24], [0, 0, 1]]), D1=np.zeros(3))
    with pytest.raises(ReconError, match=r"e\.yaml: malformed distortion coefficients \(3 values\)"):
        parse_intrinsics(p, 64, 48)
    with pytest.raises(ReconError, match="nope.txt: intrinsics file not found"):
        parse_intrinsics(tmp_path / "nope.txt", 64, 48)


def test_unstated_resolution_far_off_centre_is_refused(tmp_path):
    # K of 1920x1080 frames given for 640x360 frames, no size stated: cx = 960 lies outside them
    (tmp_path / "K.txt").write_text("1000 0 960\n0 1000 540\n0 0 1\n")
    with pytest.raises(ReconError, match=r"K\.txt: principal point \(960, 540\) is far from the centre"):
        parse_intrinsics(tmp_path / "K.txt", 640, 360)


# --------------------------------------------------------------------------- video
def smooth_frame(i: int, w: int = 64, h: int = 48) -> np.ndarray:
    """BGR uint8: a broad gradient that moves with i (survives mp4v compression)."""
    y, x = np.mgrid[0:h, 0:w].astype(np.float32)
    img = np.stack([100 + 80 * np.sin((x + 3 * i) / 9), 120 + 60 * np.cos(y / 7),
                    90 + 5 * i + 0 * x], axis=-1)
    return np.clip(img, 0, 255).astype(np.uint8)


def write_video(path: Path, n: int = 10, fps: float = 12.5, fourcc: str = "mp4v", w: int = 64, h: int = 48) -> Path:
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), fps, (w, h))
    assert vw.isOpened()
    for i in range(n):
        vw.write(smooth_frame(i, w, h))
    vw.release()
    return path


def test_video_sequence(tmp_path):
    clip = write_video(tmp_path / "clip.mp4")
    (tmp_path / "K.txt").write_text("60 0 32\n0 60 24\n0 0 1\n")
    assert detect_layout(clip) == "video"
    seq = open_sequence(str(clip))
    assert len(seq) == 10 and seq.layout == "video" and seq.fps == pytest.approx(12.5)
    np.testing.assert_allclose(seq.timestamps(), np.arange(10) / 12.5)
    assert K_of(seq.intrinsics) == (60, 60, 32, 24, 64, 48) and seq.intrinsics_source.endswith("K.txt")
    for i in (0, 1, 2, 7, 3, 9):  # sequential, then jumps back and forth
        f = seq.frame(i)
        assert f.image.shape == (48, 64, 3) and f.image.dtype == np.float32 and f.depth is None
        expected = smooth_frame(i)[..., ::-1] / 255.0
        assert np.abs(f.image - expected).mean() < 4 / 255
    assert seq.frame(5, size=(32, 24)).intrinsics.fx == 30
    s = seq.summary()
    assert s["layout"] == "video" and s["fps"] == pytest.approx(12.5) and not s["undistorted"]
    assert not Path(s["root"]).is_absolute()


def test_video_intrinsics_next_to_it_override_and_folder(tmp_path):
    clip = write_video(tmp_path / "clip.avi", fourcc="MJPG")
    with pytest.raises(ReconError, match=r"clip\.avi: no intrinsics for this video; pass --intrinsics"):
        open_sequence(str(clip))
    (tmp_path / "clip.json").write_text(json.dumps({"fx": 120, "fy": 120, "cx": 64, "cy": 48, "width": 128,
                                                    "height": 96}))
    assert K_of(open_sequence(str(clip)).intrinsics) == (60, 60, 32, 24, 64, 48)  # <stem>.json, halved
    seq = open_sequence(str(clip), intrinsics="50,51,31,23")
    assert K_of(seq.intrinsics) == (50, 51, 31, 23, 64, 48) and seq.intrinsics_source == "inline"
    # a folder holding only the video (and its intrinsics) opens as the video
    assert detect_layout(tmp_path) == "video" and len(open_sequence(str(tmp_path))) == 10
    # a video under the data root by spec
    (tmp_path / "root" / "synthetic").mkdir(parents=True)
    write_video(tmp_path / "root" / "synthetic" / "v.mp4", n=3)
    assert len(open_sequence("synthetic/v.mp4", tmp_path / "root", intrinsics="50,50,32,24")) == 3


@pytest.mark.parametrize("name,fourcc", [("cut.mp4", "mp4v")])
def test_truncated_video_fails_at_open(tmp_path, name, fourcc):
    """An mp4 cut before its index cannot be opened at all (truncated avi / mkv open and their lost
    frames are bad frames: tests/test_bad_frames.py)."""
    full = write_video(tmp_path / f"full{Path(name).suffix}", n=20, fourcc=fourcc)
    data = full.read_bytes()
    (tmp_path / name).write_bytes(data[: int(len(data) * 0.7)])
    with pytest.raises(ReconError) as e:
        open_sequence(str(tmp_path / name), intrinsics="50,50,32,24")
    msg = str(e.value)
    assert name in msg and "\n" not in msg and ("truncated" in msg) and "re-encode" in msg


def test_zero_frame_and_empty_video(tmp_path, capsys):
    vw = cv2.VideoWriter(str(tmp_path / "zero.mp4"), cv2.VideoWriter_fourcc(*"mp4v"), 10, (64, 48))
    vw.release()
    (tmp_path / "empty.mkv").write_bytes(b"")
    for name in ("zero.mp4", "empty.mkv"):
        code = main(["info", "--sequence", str(tmp_path / name), "--intrinsics", "50,50,32,24"])
        err = capsys.readouterr().err
        assert code == 2 and name in err and err.count("\n") == 1 and "Traceback" not in err, err


def test_info_on_video_json(tmp_path, capsys):
    clip = write_video(tmp_path / "clip.mp4", n=4)
    assert main(["info", "--sequence", str(clip), "--intrinsics", "60,60,32,24", "--json", "--check"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["frames"] == 4 and s["layout"] == "video" and s["check"]["frames_read"] == 4
    assert s["intrinsics"]["fx"] == 60 and s["intrinsics_source"] == "inline"


# --------------------------------------------------------------------------- intrinsics override for every layout
def test_override_replaces_own_calibration(tmp_path):
    kf = write_scared(tmp_path / "kf")  # 32x24 frames, KL of frame_data
    seq = open_sequence(str(kf), intrinsics="20,21,16,12")
    assert K_of(seq.intrinsics) == (20, 21, 16, 12, 32, 24) and seq.summary()["intrinsics_source"] == "inline"
    assert seq.frame(0).intrinsics.fx == 20
    ham = write_hamlyn(tmp_path / "ham")
    (ham / "intrinsics.txt").unlink()  # not needed with --intrinsics
    assert open_sequence(str(ham), intrinsics="20,21,16,12").intrinsics.fy == 21


# --------------------------------------------------------------------------- undistortion
K_TEST = np.array([[120.0, 0, 79.5], [0, 118.0, 59.5], [0, 0, 1]])
DIST_TEST = (-0.28, 0.09, 0.002, -0.0015, -0.01)  # k1, k2, p1, p2, k3: strong barrel


def forward_distort(x: np.ndarray, y: np.ndarray, d=DIST_TEST) -> tuple[np.ndarray, np.ndarray]:
    """OpenCV's distortion model on normalised coordinates (its documented formula)."""
    k1, k2, p1, p2, k3 = d
    r2 = x * x + y * y
    radial = 1 + k1 * r2 + k2 * r2 ** 2 + k3 * r2 ** 3
    return (x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x),
            y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y)


def distortion_maps(w: int, h: int, K=K_TEST) -> tuple[np.ndarray, np.ndarray]:
    """For every pixel of the raw (distorted) image, where it samples the ideal pinhole image:
    the inverse of ``forward_distort`` by fixed-point iteration, checked by its residual."""
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    xd, yd = (u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1]
    x, y = xd.copy(), yd.copy()
    for _ in range(200):
        fx, fy = forward_distort(x, y)
        x, y = x + (xd - fx), y + (yd - fy)
    fx, fy = forward_distort(x, y)
    assert max(np.abs(fx - xd).max(), np.abs(fy - yd).max()) < 1e-10
    return (x * K[0, 0] + K[0, 2]).astype(np.float32), (y * K[1, 1] + K[1, 2]).astype(np.float32)


def ideal_image(w: int = 160, h: int = 120) -> np.ndarray:
    """(h, w, 3) float32 RGB in [0, 1]: smooth, so bilinear resampling is nearly exact."""
    v, u = np.mgrid[0:h, 0:w].astype(np.float32)
    return np.stack([0.5 + 0.4 * np.sin(u / 11 + v / 17), 0.5 + 0.4 * np.cos(v / 9), 0.5 + 0.3 * np.sin((u - v) / 13)],
                    axis=-1).astype(np.float32)


def psnr(a: np.ndarray, b: np.ndarray) -> float:
    return float(10 * np.log10(1.0 / np.mean((a - b) ** 2)))


@pytest.fixture
def distorted_folder(tmp_path):
    """Folder of 2 raw 16-bit frames of ``ideal_image`` through the lens, and a JSON with K and dist;
    a Hamlyn-layout twin with piecewise-constant GT depth distorted the same way (nearest)."""
    w, h = 160, 120
    mx, my = distortion_maps(w, h)
    ideal = ideal_image(w, h)
    raw = cv2.remap(ideal, mx, my, cv2.INTER_LINEAR)
    folder = tmp_path / "raw"
    folder.mkdir()
    for i in range(2):
        cv2.imwrite(str(folder / f"{i}.png"), np.round(raw[..., ::-1] * 65535).astype(np.uint16))
    calib = {"K": K_TEST.tolist(), "dist": list(DIST_TEST), "width": w, "height": h}
    (folder / "intrinsics.json").write_text(json.dumps(calib))
    # GT depth: 10 mm steps every 20 columns of the ideal image
    v, u = np.mgrid[0:h, 0:w]
    depth_ideal = (50 + 10 * (u // 20)).astype(np.uint16)
    depth_raw = cv2.remap(depth_ideal, mx, my, cv2.INTER_NEAREST)
    ham = tmp_path / "ham"
    (ham / "color").mkdir(parents=True)
    (ham / "depth").mkdir()
    cv2.imwrite(str(ham / "color" / "0000000000.png"), np.round(raw[..., ::-1] * 65535).astype(np.uint16))
    cv2.imwrite(str(ham / "depth" / "0000000000.png"), depth_raw)
    (ham / "calib.json").write_text(json.dumps(calib))
    return folder, ham, ideal, raw, depth_ideal


def interior(a: np.ndarray, margin: int = 16) -> np.ndarray:
    return a[margin:-margin, margin:-margin]


def test_undistortion_recovers_ideal_frames(distorted_folder):
    folder, _, ideal, raw, _ = distorted_folder
    seq = open_sequence(str(folder))
    f = seq.frame(0)
    assert seq.undistorting and f.intrinsics.dist is None and seq.intrinsics.dist is None
    np.testing.assert_allclose(seq.intrinsics.K, K_TEST)  # same K: the undistorted camera
    err_raw = np.abs(interior(raw) - interior(ideal)).mean()
    err = np.abs(interior(f.image) - interior(ideal)).mean()
    assert err_raw > 0.03  # the lens visibly moves the interior
    assert err < 0.002 and psnr(interior(f.image), interior(ideal)) > 50, (err, err_raw)  # ~65 dB here
    s = seq.summary()
    assert s["undistorted"] and s["distortion"] == pytest.approx(list(DIST_TEST)) and s["intrinsics"]["dist"] is None
    # at half size: one table for that size, same result as the ideal image downscaled
    half = seq.frame(1, size=(80, 60))
    ideal_half = cv2.resize(ideal, (80, 60), interpolation=cv2.INTER_AREA)
    assert np.abs(interior(half.image, 8) - interior(ideal_half, 8)).mean() < 0.006
    assert half.intrinsics.fx == pytest.approx(60.0) and half.intrinsics.dist is None
    assert set(seq._undistorters) == {(seq.calibration, (80, 60))}  # the cache holds the last size only
    # undistort=False: raw frames and the calibration with its coefficients
    off = open_sequence(str(folder), undistort=False)
    np.testing.assert_allclose(off.frame(0).image, raw, atol=1 / 65535 + 1e-6)
    assert off.intrinsics.dist == pytest.approx(DIST_TEST) and not off.summary()["undistorted"]


def test_undistortion_of_gt_depth_is_nearest(distorted_folder):
    _, ham, ideal, _, depth_ideal = distorted_folder
    seq = open_sequence(str(ham), intrinsics=str(ham / "calib.json"))
    f = seq.frame(0)
    assert set(np.unique(f.depth)) <= set(np.unique(depth_ideal).astype(np.float32)) | {0.0}  # no blends
    agree = (interior(f.depth) == interior(depth_ideal)).mean()
    assert agree > 0.97, agree  # only step edges may differ by one pixel
    assert np.abs(interior(f.image) - interior(ideal)).mean() < 0.004


def test_gt_depth_alone_equals_the_frames_depth(distorted_folder):
    _, ham, _, _, depth_ideal = distorted_folder
    seq = open_sequence(str(ham), intrinsics=str(ham / "calib.json"))
    d = seq.gt_depth(0)  # without decoding the image (recon run's evaluation reads it so)
    np.testing.assert_array_equal(d, seq.frame(0).depth)
    assert (interior(d) == interior(depth_ideal)).mean() > 0.97  # undistorted, not raw
