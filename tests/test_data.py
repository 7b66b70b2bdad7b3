"""Sequence loaders (SCARED extracted/download, Hamlyn, plain folder), specs, and bad input.

Fixtures are tiny trees written directly with OpenCV / tifffile / tarfile, independently of the
loaders. TIFFs are written with tifffile in X, Y, Z channel order (as SCARED stores them), so the
"Z is OpenCV's channel 0" fact is exercised rather than assumed.
"""

from __future__ import annotations

import io
import json
import tarfile
from pathlib import Path

import cv2
import numpy as np
import pytest
import tifffile

from data_fixtures import (H, W, camera_pose, expected_depth, frame_bgr, write_download, write_hamlyn,
                           write_scared, xyz_image)
from recon.cli import main
from recon.data import detect_layout, open_sequence, resolve_data_root
from recon.data.scared import ScaredDownloadSequence, ScaredSequence, TarMembers, _SCENE_POINTS_RE
from recon.data.types import Intrinsics
from recon.errors import ReconError


def run_info(capsys, *args) -> tuple[int, str, str]:
    code = main(["info", *map(str, args)])
    out, err = capsys.readouterr()
    return code, out, err


# --------------------------------------------------------------------------- data root and specs
def test_resolve_data_root(monkeypatch, tmp_path):
    monkeypatch.delenv("RECON_DATA", raising=False)
    assert resolve_data_root() == Path("data")
    monkeypatch.setenv("RECON_DATA", str(tmp_path))
    assert resolve_data_root() == tmp_path
    assert resolve_data_root(tmp_path / "x") == tmp_path / "x"


def test_specs_resolve_reference_and_download_names(tmp_path):
    write_scared(tmp_path / "scared" / "dataset1" / "keyframe1")
    write_scared(tmp_path / "scared" / "dataset_2" / "keyframe_3")
    # datasets 8/9 are downloaded with keyframes 0-4, which the reference renames 1-5
    write_scared(tmp_path / "scared" / "dataset_8" / "keyframe_0")
    write_scared(tmp_path / "synthetic" / "demo")
    assert open_sequence("scared/d1k1", tmp_path).root == tmp_path / "scared" / "dataset1" / "keyframe1"
    assert open_sequence("scared/d2k3", tmp_path).root == tmp_path / "scared" / "dataset_2" / "keyframe_3"
    assert open_sequence("scared/d8k1", tmp_path).root == tmp_path / "scared" / "dataset_8" / "keyframe_0"
    assert open_sequence("scared/dataset1/keyframe1", tmp_path).name == "dataset1/keyframe1"
    assert open_sequence("synthetic/demo", tmp_path).root == tmp_path / "synthetic" / "demo"
    kf = tmp_path / "scared" / "dataset1" / "keyframe1"
    for p in (kf, kf / "image_02", kf / "image_02" / "data"):  # the keyframe or its subfolders
        assert open_sequence(str(p)).root == kf


# --------------------------------------------------------------------------- SCARED extracted
def test_scared_depth_is_z_channel_cropped_to_left_view(tmp_path):
    seq = open_sequence(str(write_scared(tmp_path / "kf")))
    assert detect_layout(tmp_path / "kf") == "scared" and len(seq) == 4 and seq.has_depth
    for i in range(4):
        np.testing.assert_allclose(seq.frame(i).depth, expected_depth(i), rtol=0, atol=1e-5)
    assert seq.frame_ids == [1, 2, 3, 4]


def test_scared_image_is_rgb(tmp_path):
    seq = open_sequence(str(write_scared(tmp_path / "kf")))
    img = seq.frame(1).image
    assert img.shape == (H, W, 3) and img.dtype == np.float32
    np.testing.assert_allclose(img[0, 0], np.array([170, 100, 60]) / 255, atol=1e-6)  # R, G, B


def test_scared_pose_direction(tmp_path):
    """T_world_cam = inv(camera-pose): camera i's centre is at world x = 2i, and a world point
    mapped into camera i by camera-pose comes back to where it was."""
    seq = open_sequence(str(write_scared(tmp_path / "kf")))
    P_world = np.array([5.0, -3.0, 60.0, 1.0])
    for i in range(4):
        T = seq.frame(i).T_world_cam
        np.testing.assert_allclose(T[:3, 3], [2.0 * i, 0, 0], atol=1e-12)
        a = np.deg2rad(10 * i)  # camera z axis (optical axis) in the world: rotated about y
        np.testing.assert_allclose(T[:3, 2], [np.sin(a), 0, np.cos(a)], atol=1e-12)
        p_cam = camera_pose(i) @ P_world
        np.testing.assert_allclose(T @ p_cam, P_world, atol=1e-9)
    # relative motion pose_i pose_{i-1}^-1 maps camera i-1 points into camera i
    T1, T0 = seq.frame(1).T_world_cam, seq.frame(0).T_world_cam
    rel = camera_pose(1) @ np.linalg.inv(camera_pose(0))
    np.testing.assert_allclose(np.linalg.inv(T1) @ T0, rel, atol=1e-12)


def test_scared_intrinsics_normalised_without_calibration(tmp_path):
    kf = write_scared(tmp_path / "kf")
    for p in (kf / "image_02" / "data" / "frame_data").iterdir():  # drop camera-calibration too
        p.write_text(json.dumps({"camera-pose": json.loads(p.read_text())["camera-pose"]}))
    seq = open_sequence(str(kf))
    K = seq.intrinsics
    assert (K.fx, K.fy, K.cx, K.cy) == pytest.approx((0.82 * W, 1.02 * H, 0.5 * W, 0.5 * H))
    K320 = seq.frame(0, size=(320, 256)).intrinsics
    assert (K320.fx, K320.fy, K320.cx, K320.cy, K320.width, K320.height) == pytest.approx(
        (262.4, 261.12, 160.0, 128.0, 320, 256))


def test_scared_calibration_rescaled_to_frames(tmp_path):
    # M1 for SCARED's 1280x1024 views; frames are 40x32 (1/32): K must be divided by 32
    kf = tmp_path / "kf"
    write_scared(kf, calib_K=np.array([[1024.0, 0, 656], [0, 1056, 496], [0, 0, 1]]))
    data = kf / "image_02" / "data"
    for i in range(4):  # replace frames by 40x32 ones, GT matching
        cv2.imwrite(str(data / f"{i + 1:010d}.png"), frame_bgr(i, 40, 32))
        tifffile.imwrite(data / "groundtruth" / f"scene_points{i:06d}.tiff", xyz_image(i, 32, 40), photometric="rgb")
    K = open_sequence(str(kf)).intrinsics
    assert (K.fx, K.fy, K.cx, K.cy) == pytest.approx((32.0, 33.0, 20.5, 15.5))
    # without the yaml: frame_data's KL (also for 1280x1024)
    (kf / "endoscope_calibration.yaml").unlink()
    seq = open_sequence(str(kf))
    assert (seq.intrinsics.fx, seq.intrinsics.cx) == pytest.approx((1000 / 32, 20.0))
    assert "frame_data000000.json" in seq.intrinsics_source
    # forcing the reference's normalised approximation
    K = ScaredSequence(kf, intrinsics="normalised").intrinsics
    assert (K.fx, K.fy) == pytest.approx((0.82 * 40, 1.02 * 32))


def test_scared_nan_is_unknown_and_right_side(tmp_path):
    kf = write_scared(tmp_path / "kf", tall_gt=False)
    xyz = xyz_image(0)
    xyz[2, 3] = np.nan
    xyz[4, 5, 2] = 0.0  # Z = 0: unknown
    tifffile.imwrite(kf / "image_02" / "data" / "groundtruth" / "scene_points000000.tiff", xyz, photometric="rgb")
    f = open_sequence(str(kf)).frame(0)
    assert f.depth[2, 3] == 0 and f.depth[4, 5] == 0 and f.depth_valid.sum() == W * H - 2
    with pytest.raises(ReconError, match="image_03"):
        ScaredSequence(kf, side="r")


# --------------------------------------------------------------------------- SCARED download
def test_scared_download_read_in_place(tmp_path):
    kf = write_download(tmp_path / "dataset_1" / "keyframe_1")
    assert detect_layout(kf) == "scared-download"
    seq = open_sequence(str(kf))
    assert isinstance(seq, ScaredDownloadSequence) and len(seq) == 5 and seq.has_depth and seq.has_poses
    assert seq.frame_ids == [1, 2, 3, 4, 5]
    order = [0, 1, 2, 3, 4, 1, 4, 0]  # sequential, then a backward seek, then jumps
    for i in order:
        f = seq.frame(i)
        assert f.image.shape == (H, W, 3)
        rgb = frame_bgr(i)[0, 0, ::-1] / 255.0  # the top (left) view; the bottom is grey 128
        np.testing.assert_allclose(f.image.reshape(-1, 3).mean(0), rgb, atol=6 / 255)
        np.testing.assert_allclose(f.depth, expected_depth(i), atol=1e-5)
        np.testing.assert_allclose(f.T_world_cam, np.linalg.inv(camera_pose(i)), atol=1e-12)
    K = seq.intrinsics
    assert (K.fx, K.fy, K.cx, K.cy, K.width, K.height) == pytest.approx((0.82 * W, 1.02 * H, W / 2, H / 2, W, H))
    right = ScaredDownloadSequence(kf, side="r")
    np.testing.assert_allclose(right.frame(2).image.mean(), 128 / 255, atol=4 / 255)
    assert not right.has_depth


def test_tar_members_out_of_order_and_streaming(tmp_path):
    order = [3, 0, 2, 1, 4]
    path = tmp_path / "sp.tar.gz"
    with tarfile.open(path, "w:gz") as tar:
        for i in order:
            payload = f"member {i}".encode()
            info = tarfile.TarInfo(f"some/dir/scene_points{i:06d}.tiff")
            info.size = len(payload)
            tar.addfile(info, io.BytesIO(payload))
    reader = TarMembers(path, _SCENE_POINTS_RE, cache_size=2)
    for i in [0, 1, 2, 3, 4, 2, 0]:
        assert reader.get(i) == f"member {i}".encode()
        assert len(reader._cache) <= 2 and (reader._tar is None or not reader._tar.members)
    with pytest.raises(ReconError, match="no member for frame index 9"):
        reader.get(9)


# --------------------------------------------------------------------------- Hamlyn and folders
def test_hamlyn(tmp_path):
    write_hamlyn(tmp_path / "hamlyn" / "rectified01")
    seq = open_sequence("hamlyn/rectified01", tmp_path)
    assert seq.layout == "hamlyn" and len(seq) == 3 and seq.has_depth and not seq.has_poses
    f = seq.frame(2)
    assert f.depth.dtype == np.float32 and f.depth[0, 0] == 0 and f.depth[0, 1] == 0 and f.depth[5, 5] == 122
    np.testing.assert_allclose(seq.intrinsics.K, [[30, 0, 16], [0, 29, 12], [0, 0, 1]])


def test_plain_folder_natural_order_and_json_intrinsics(tmp_path):
    for k, i in enumerate([10, 2, 1]):
        cv2.imwrite(str(tmp_path / f"frame{i}.png"), frame_bgr(k))
    (tmp_path / "intrinsics.json").write_text(json.dumps(
        {"fx": 64.0, "fy": 48.0, "cx": 32.0, "cy": 24.0, "width": 2 * W, "height": 2 * H}))
    seq = open_sequence(str(tmp_path))
    assert seq.layout == "folder" and [p.name for p in seq.files] == ["frame1.png", "frame2.png", "frame10.png"]
    assert seq.intrinsics == Intrinsics(32.0, 24.0, 16.0, 12.0, W, H)
    assert not seq.has_depth and seq.frame(0).T_world_cam is None


def test_read_intrinsics_file_by_suffix(tmp_path):
    from recon.data.folder import read_intrinsics_file

    # JSON {"K"} for 200x100, read at 100x50: every entry of rows 0 and 1 halves.
    (tmp_path / "k.json").write_text(json.dumps({"K": [[80, 0, 100], [0, 60, 50], [0, 0, 1]],
                                                 "width": 200, "height": 100}))
    np.testing.assert_allclose(read_intrinsics_file(tmp_path / "k.json", 100, 50).K,
                               [[40, 0, 50], [0, 30, 25], [0, 0, 1]])
    # 4x4 text matrix: its upper-left 3x3, for the size asked.
    np.savetxt(tmp_path / "k.txt", [[50, 0, 32, 0], [0, 51, 24, 0], [0, 0, 1, 0], [0, 0, 0, 1]])
    np.testing.assert_allclose(read_intrinsics_file(tmp_path / "k.txt", 64, 48).K,
                               [[50, 0, 32], [0, 51, 24], [0, 0, 1]])
    # OpenCV calibration with M1 whose principal point is at the frames' centre: no rescaling.
    fs = cv2.FileStorage(str(tmp_path / "calib.yaml"), cv2.FILE_STORAGE_WRITE)
    fs.write("M1", np.array([[70.0, 0, 32], [0, 71, 24], [0, 0, 1]]))
    fs.release()
    np.testing.assert_allclose(read_intrinsics_file(tmp_path / "calib.yaml", 64, 48).K,
                               [[70, 0, 32], [0, 71, 24], [0, 0, 1]])
    with pytest.raises(ReconError, match="missing.txt: intrinsics file not found"):
        read_intrinsics_file(tmp_path / "missing.txt", 64, 48)
    (tmp_path / "bad.json").write_text('{"K": [[0, 0, 1], [0, 1, 1], [0, 0, 1]]}')
    with pytest.raises(ReconError, match="bad.json: malformed intrinsics"):
        read_intrinsics_file(tmp_path / "bad.json", 64, 48)


def test_info_prints_summary(tmp_path, capsys):
    kf = write_scared(tmp_path / "kf")
    code, out, _ = run_info(capsys, "--sequence", kf, "--json", "--check")
    s = json.loads(out)
    assert code == 0 and s["frames"] == 4 and s["layout"] == "scared" and s["gt_depth"] and s["gt_poses"]
    assert s["check"] == {"frames_read": 4, "gt_valid_pixels": 4 * W * H}
    code, out, _ = run_info(capsys, "--sequence", kf)
    assert code == 0 and "intrinsics" in out and "fx=25," in out  # KL (1280x1024) scaled to 32x24


# --------------------------------------------------------------------------- bad input (exit status 2)
def expect_error(capsys, fragments, *args):
    code, out, err = run_info(capsys, *args)
    assert code == 2, (out, err)
    assert "Traceback" not in err and err.count("\n") == 1, err
    for frag in fragments:
        assert frag in err, err
    return err


def test_bad_missing_data_root(tmp_path, capsys):
    expect_error(capsys, [str(tmp_path / "nope"), "data root does not exist", "--data-root"],
                 "--sequence", "scared/d1k1", "--data-root", tmp_path / "nope")


def test_bad_missing_sequence(tmp_path, capsys):
    (tmp_path / "scared").mkdir()
    expect_error(capsys, ["dataset1/keyframe1", "not found"], "--sequence", "scared/d1k1", "--data-root", tmp_path)
    expect_error(capsys, ["synthetic/x", "not found"], "--sequence", "synthetic/x", "--data-root", tmp_path)


def test_bad_unknown_spec_prefix(tmp_path, capsys):
    expect_error(capsys, ["foo/bar", "known spec", "scared/"], "--sequence", "foo/bar", "--data-root", tmp_path)


def test_bad_empty_folder(tmp_path, capsys):
    expect_error(capsys, [str(tmp_path), "empty folder"], "--sequence", tmp_path)
    (tmp_path / "kf" / "image_02" / "data").mkdir(parents=True)
    expect_error(capsys, ["image_02", "empty folder"], "--sequence", tmp_path / "kf")


def test_bad_corrupt_or_truncated_image(tmp_path, capsys):
    kf = write_scared(tmp_path / "kf")
    data = kf / "image_02" / "data"
    p = data / "0000000003.png"
    p.write_bytes(p.read_bytes()[:40])  # truncated
    err = expect_error(capsys, ["0000000003.png", "cannot decode"], "--sequence", kf, "--check")
    assert "corrupt or truncated" in err
    (data / "0000000001.png").write_bytes(b"not a png")  # frame 0 is validated on open
    expect_error(capsys, ["0000000001.png", "cannot decode"], "--sequence", kf)


def test_bad_grayscale_image(tmp_path, capsys):
    cv2.imwrite(str(tmp_path / "a.png"), np.zeros((H, W), np.uint8))
    np.savetxt(tmp_path / "K.txt", np.eye(3))
    expect_error(capsys, ["a.png", "grayscale"], "--sequence", tmp_path)


def test_bad_frames_of_different_sizes(tmp_path, capsys):
    kf = write_scared(tmp_path / "kf")
    cv2.imwrite(str(kf / "image_02" / "data" / "0000000004.png"), frame_bgr(0, 30, 24))
    expect_error(capsys, ["0000000004.png", "0000000001.png", "30x24", "32x24"], "--sequence", kf, "--check")


def test_bad_missing_or_malformed_intrinsics(tmp_path, capsys):
    folder = tmp_path / "f"
    folder.mkdir()
    cv2.imwrite(str(folder / "a.png"), frame_bgr(0))
    expect_error(capsys, [str(folder), "no intrinsics file", "intrinsics.txt"], "--sequence", folder)
    (folder / "intrinsics.txt").write_text("1 0 2\n0 1\n")
    expect_error(capsys, ["intrinsics.txt", "malformed intrinsics"], "--sequence", folder)
    (folder / "intrinsics.txt").unlink()
    (folder / "intrinsics.json").write_text('{"fx": 1}')
    expect_error(capsys, ["intrinsics.json", "malformed intrinsics"], "--sequence", folder)
    ham = write_hamlyn(tmp_path / "ham")
    (ham / "intrinsics.txt").unlink()
    expect_error(capsys, ["intrinsics.txt", "missing"], "--sequence", ham)


def test_bad_malformed_calibration(tmp_path, capsys):
    kf = write_scared(tmp_path / "kf")
    (kf / "endoscope_calibration.yaml").write_text("%YAML:1.0\nM1: [1, 2\n: : x\n")
    expect_error(capsys, ["endoscope_calibration.yaml", "malformed calibration"], "--sequence", kf)
    fs = cv2.FileStorage(str(kf / "endoscope_calibration.yaml"), cv2.FILE_STORAGE_WRITE)
    fs.write("D1", np.zeros((1, 5)))
    fs.release()
    expect_error(capsys, ["endoscope_calibration.yaml", "M1 or K1"], "--sequence", kf)
    p = kf / "image_02" / "data" / "frame_data" / "frame_data000002.json"
    (kf / "endoscope_calibration.yaml").unlink()
    p.write_text('{"camera-pose": [[1, 0')
    expect_error(capsys, ["frame_data000002.json", "malformed JSON"], "--sequence", kf, "--check")


def test_bad_nan_inf_in_gt_depth(tmp_path, capsys):
    kf = write_scared(tmp_path / "kf", tall_gt=False)
    xyz = xyz_image(1)
    xyz[3, 3, 2] = np.inf  # Z
    tifffile.imwrite(kf / "image_02" / "data" / "groundtruth" / "scene_points000001.tiff", xyz, photometric="rgb")
    expect_error(capsys, ["scene_points000001.tiff", "infinite"], "--sequence", kf, "--check")
    # Hamlyn does not document NaN: a float depth map holding NaN is an error
    ham = write_hamlyn(tmp_path / "ham")
    (ham / "depth" / "0000000001.png").unlink()
    d = np.full((H, W), 100.0, np.float32)
    d[1, 1] = np.nan
    tifffile.imwrite(ham / "depth" / "0000000001.tiff", d)
    expect_error(capsys, ["0000000001.tiff", "NaN"], "--sequence", ham, "--check")


def test_bad_download_truncated_archive(tmp_path, capsys):
    kf = write_download(tmp_path / "kf")
    p = kf / "data" / "scene_points.tar.gz"
    p.write_bytes(p.read_bytes()[: len(p.read_bytes()) // 2])
    expect_error(capsys, ["scene_points.tar.gz", "truncated"], "--sequence", kf, "--check")


def test_download_sequence_pickles_for_dataloader_workers(tmp_path):
    import pickle

    seq = open_sequence(str(write_download(tmp_path / "kf", n=4)))
    seq.frame(1)  # open capture and archive stream
    clone = pickle.loads(pickle.dumps(seq))
    np.testing.assert_allclose(clone.frame(2).depth, expected_depth(2), atol=1e-5)
    np.testing.assert_allclose(clone.frame(2).image, seq.frame(2).image, atol=0)


# --------------------------------------------------------------------------- distortion coefficients of SCARED files
def test_scared_distortion_is_read_and_undistorts(tmp_path):
    """D1 of endoscope_calibration.yaml (and DL of frame_data) are read, not ignored: non-zero
    coefficients make frame() undistort and the summary says so; all-zero ones (what recon synth
    writes) leave the frames as they are."""
    kf = tmp_path / "kf"
    write_scared(kf, calib_K=np.array([[1024.0, 0, 640], [0, 1024, 480], [0, 0, 1]]))  # 32x24 frames
    seq = open_sequence(str(kf))
    assert not seq.undistorting and seq.summary()["distortion"] is None
    fs = cv2.FileStorage(str(kf / "endoscope_calibration.yaml"), cv2.FILE_STORAGE_WRITE)
    fs.write("M1", np.array([[1024.0, 0, 640], [0, 1024, 480], [0, 0, 1]]))
    fs.write("D1", np.array([[0.3, 0.0, 0.0, 0.0, 0.0]]))
    fs.release()
    seq = open_sequence(str(kf))
    s = seq.summary()
    assert seq.undistorting and s["undistorted"] and s["distortion"] == [0.3, 0, 0, 0, 0]
    assert s["intrinsics"]["dist"] is None and seq.calibration.dist == (0.3, 0, 0, 0, 0)
    f = seq.frame(0)
    # pincushion: the corner samples outside the raw frame (black, depth unknown), the centre is kept
    assert f.image[0, 0].max() == 0 and f.depth[0, 0] == 0
    np.testing.assert_allclose(f.image[12, 16], np.array([200, 100, 20]) / 255, atol=1e-6)
    assert not open_sequence(str(kf), undistort=False).undistorting
    # frame_data's DL when there is no calibration file
    (kf / "endoscope_calibration.yaml").unlink()
    for p in (kf / "image_02" / "data" / "frame_data").iterdir():
        d = json.loads(p.read_text())
        d["camera-calibration"]["DL"] = [-0.1, 0.01, 0, 0, 0]
        p.write_text(json.dumps(d))
    assert open_sequence(str(kf)).calibration.dist == (-0.1, 0.01, 0, 0, 0)


def test_gt_export_and_eval_undistort_like_the_inputs_or_not_like_the_reference(tmp_path, capsys):
    """With D1 in the calibration, export-gt / eval-depth compare against undistorted GT by
    default (recon undistorts its inputs) and against the raw TIFF depth with --no-undistort
    (the reference's protocol)."""
    kf = write_scared(tmp_path / "kf", calib_K=np.array([[1024.0, 0, 640], [0, 1024, 480], [0, 0, 1]]))
    fs = cv2.FileStorage(str(kf / "endoscope_calibration.yaml"), cv2.FILE_STORAGE_WRITE)
    fs.write("M1", np.array([[1024.0, 0, 640], [0, 1024, 480], [0, 0, 1]]))
    fs.write("D1", np.array([[0.3, 0.0, 0.0, 0.0, 0.0]]))
    fs.release()
    raw = np.stack([expected_depth(i) for i in range(4)])  # the TIFFs' Z, by the fixture's own formula
    assert main(["export-gt", "--sequence", str(kf), "--out", str(tmp_path / "raw.npz"), "--no-undistort"]) == 0
    assert main(["export-gt", "--sequence", str(kf), "--out", str(tmp_path / "und.npz")]) == 0
    with np.load(tmp_path / "raw.npz") as a, np.load(tmp_path / "und.npz") as b:
        np.testing.assert_allclose(a["data"], raw, atol=1e-5)
        np.testing.assert_array_equal(b["data"], np.stack([open_sequence(str(kf)).gt_depth(i) for i in range(4)]))
        assert not np.allclose(b["data"], raw)
    np.save(tmp_path / "pred.npy", raw)  # the raw GT as a prediction: perfect only against the raw GT
    for extra, perfect in (([], False), (["--no-undistort"], True)):
        assert main(["eval-depth", "--pred", str(tmp_path / "pred.npy"), "--gt", str(kf), "--json",
                     str(tmp_path / "e.json"), *extra]) == 0
        abs_rel = json.loads((tmp_path / "e.json").read_text())["abs_rel"]["mean"]
        assert (abs_rel < 1e-6) == perfect, (extra, abs_rel)
    capsys.readouterr()
