"""Broken streams (issue 28 item 4): a corrupt frame, a frame of another size, a truncated or
damaged video and a variable frame rate, under ``--on-bad-frame skip|fail`` and its limit.

Expected values are independent of the code: frame numbers and times are those the test wrote
(positions / the nominal 30 fps of plain folders, the PTS given to the video writer), image
content is compared with the frames the test encoded.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from recon.cli import main
from recon.data import open_sequence
from recon.data.badframes import (
    BadFrameConfig,
    SkippedFrame,
    bad_frame_limit,
    guard_frames,
    parse_bad_frame_limit,
)
from recon.errors import ReconError

W, H, N = 96, 64, 20
NOMINAL_FPS = 30.0  # plain folders carry no clock (recon.trajectory.NOMINAL_FPS; FACTS: TUM seconds)


def frame_bgr(i: int, w: int = W, h: int = H) -> np.ndarray:
    """A textured, frame-dependent BGR uint8 image (moves with i; survives JPEG)."""
    y, x = np.mgrid[0:h, 0:w].astype(np.float32)
    img = np.stack([120 + 60 * np.sin((x + 2 * i) / 7) * np.cos(y / 5), 110 + 50 * np.cos((y + i) / 6),
                    40 + 8 * i + 20 * np.sin(x / 11)], axis=-1)
    return np.clip(img, 0, 255).astype(np.uint8)


def write_folder(folder: Path, n: int = N) -> Path:
    folder.mkdir(parents=True)
    for i in range(n):
        cv2.imwrite(str(folder / f"{i:04d}.png"), frame_bgr(i))
    (folder / "intrinsics.txt").write_text(f"{0.9 * W} 0 {W / 2}\n0 {0.9 * W} {H / 2}\n0 0 1\n")
    return folder


def corrupt(path: Path) -> None:
    data = path.read_bytes()
    path.write_bytes(data[:60] + b"\0" * 40)  # header kept, image data gone


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory) -> Path:
    import torch

    from nets import NetConfig, Networks
    from recon.checkpoints import save_checkpoint

    torch.manual_seed(0)
    nets = Networks(NetConfig(width=0.25, use_af=False, use_of=False))
    return save_checkpoint(tmp_path_factory.mktemp("w") / "tiny.ckpt", nets, {"data": {"width": W, "height": H}})


def run_args(seq: Path, out: Path, ckpt: Path, *extra: str) -> list[str]:
    return ["run", "--sequence", str(seq), "--out", str(out), "--weights", str(ckpt), "--no-progress",
            "--no-recording", "--tracking", "none", "--mask", "none", "--batch-size", "4", *extra]


def tum(path: Path) -> np.ndarray:
    return np.array([[float(v) for v in ln.split()] for ln in path.read_text().splitlines()
                     if not ln.startswith("#")])  # the header line names the columns and units


# --------------------------------------------------------------------------- the rule
def test_limit_parsing_and_counting():
    assert parse_bad_frame_limit("5%") == "5%" and parse_bad_frame_limit(" 3 ") == "3"
    assert bad_frame_limit("5%", 20) == 1 and bad_frame_limit("5%", 39) == 1 and bad_frame_limit("5%", 40) == 2
    assert bad_frame_limit("10%", 9) == 0 and bad_frame_limit("0", 100) == 0 and bad_frame_limit("7", 3) == 7
    for bad in ("-1", "101%", "x", "nan%", "1.5"):
        with pytest.raises(ReconError, match="--max-bad-frames"):
            parse_bad_frame_limit(bad)


def test_guarded_sequence_skips_and_keeps_positions(tmp_path):
    folder = write_folder(tmp_path / "f", n=10)
    corrupt(folder / "0004.png")
    seq = open_sequence(str(folder))
    with pytest.raises(ReconError, match="0004.png"):  # no rule attached: the reader's error, as before
        seq.frame(4)
    log = guard_frames(seq, BadFrameConfig(max_bad_frames="1"))
    with pytest.raises(SkippedFrame) as e:
        seq.frame(4)
    assert e.value.position == 4 and log.positions == [4]
    f5 = seq.frame(5)  # the next frame is frame 5 itself, not renumbered
    np.testing.assert_allclose(f5.image, frame_bgr(5)[..., ::-1] / 255.0, atol=1e-6)
    assert seq.frame_ids == list(range(10))
    corrupt(folder / "0007.png")
    with pytest.raises(ReconError, match=r"2 of 10 frames are unusable, more than --max-bad-frames 1.*0004\.png"):
        seq.frame(7)


# --------------------------------------------------------------------------- recon run on a folder
@pytest.fixture(scope="module")
def runs(tmp_path_factory, ckpt) -> dict:
    """A clean folder run and one with a corrupt PNG at position 7 (default rule: skip, 5 %)."""
    root = tmp_path_factory.mktemp("runs")
    clean = write_folder(root / "clean")
    broken = write_folder(root / "broken")
    corrupt(broken / "0007.png")
    assert main(run_args(clean, root / "out_clean", ckpt)) == 0
    assert main(run_args(broken, root / "out_broken", ckpt)) == 0
    return {"root": root, "broken": broken, "clean_out": root / "out_clean", "out": root / "out_broken"}


def test_run_skips_a_corrupt_png_and_names_it(runs):
    s = json.loads((runs["out"] / "summary.json").read_text())
    bad = s["input"]["bad_frames"]
    assert bad["frames"] == [7] and bad["skipped"] == 1 and bad["rule"] == "skip"
    assert "0007.png" in bad["details"][0]["reason"] and not Path(bad["details"][0]["reason"].split(":")[0]).is_absolute()
    assert any("frame 7" in n and "skipped" in n for n in s["notices"])
    assert s["depth_maps"] == N - 1 and not (runs["out"] / "depth" / "000007.png").exists()
    assert (runs["out"] / "depth" / "000006.png").is_file() and (runs["out"] / "depth" / "000008.png").is_file()


def test_trajectory_timestamps_stay_right_across_the_skipped_frame(runs):
    traj, clean = tum(runs["out"] / "trajectory.txt"), tum(runs["clean_out"] / "trajectory.txt")
    expected = np.array([i for i in range(N) if i != 7]) / NOMINAL_FPS  # frame number / fps, not renumbered
    np.testing.assert_allclose(traj[:, 0], expected, rtol=0, atol=1e-12)
    np.testing.assert_allclose(traj[:, 0], np.delete(clean[:, 0], 7), rtol=0, atol=0)
    # before the skipped frame the two runs saw the same frames: the same poses
    np.testing.assert_allclose(traj[:7, 1:], clean[:7, 1:], atol=1e-6)
    assert np.isfinite(traj).all() and len(traj) == N - 1


def test_fail_rule_stops_naming_the_file_and_writes_nothing(runs, ckpt, capfd):
    out = runs["root"] / "out_fail"
    code = main(run_args(runs["broken"], out, ckpt, "--on-bad-frame", "fail"))
    err = capfd.readouterr().err.strip().splitlines()
    assert code == 2 and len([ln for ln in err if not ln.startswith("NOTICE")]) == 1
    assert "0007.png" in err[0] and "--on-bad-frame fail" in err[0] and "Traceback" not in "".join(err)
    assert not out.exists()


def test_limit_stops_the_run(tmp_path, ckpt, capfd):
    folder = write_folder(tmp_path / "f")
    for i in (3, 11):
        corrupt(folder / f"{i:04d}.png")
    code = main(run_args(folder, tmp_path / "o", ckpt))  # 2 of 20 > 5 %
    err = capfd.readouterr().err
    assert code == 2 and "2 of 20 frames are unusable" in err and "--max-bad-frames 5%" in err
    assert "0003.png" in err and not (tmp_path / "o").exists()
    assert main(run_args(folder, tmp_path / "o", ckpt, "--max-bad-frames", "10%")) == 0  # 2 <= floor(2.0)
    s = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert s["input"]["bad_frames"]["frames"] == [3, 11] and s["input"]["bad_frames"]["limit"] == 2


def test_frame_of_another_size(tmp_path, ckpt):
    folder = write_folder(tmp_path / "f")
    cv2.imwrite(str(folder / "0012.png"), frame_bgr(12, W - 16, H))
    assert main(run_args(folder, tmp_path / "o", ckpt)) == 0
    bad = json.loads((tmp_path / "o" / "summary.json").read_text())["input"]["bad_frames"]
    assert bad["frames"] == [12] and f"{W - 16}x{H}" in bad["details"][0]["reason"]
    assert main(["info", "--check", "--sequence", str(folder), "--on-bad-frame", "fail"]) == 2


def test_info_check_lists_skipped_frames(tmp_path, capsys):
    folder = write_folder(tmp_path / "f")
    corrupt(folder / "0009.png")
    assert main(["info", "--check", "--json", "--sequence", str(folder)]) == 0
    check = json.loads(capsys.readouterr().out)["check"]
    assert check["frames_read"] == N - 1 and check["bad_frames"]["frames"] == [9]


def test_predict_leaves_the_skipped_frame_out(tmp_path, ckpt):
    folder = write_folder(tmp_path / "f", n=10)
    corrupt(folder / "0004.png")
    out = tmp_path / "p"
    assert main(["predict", "--weights", str(ckpt), "--input", str(folder), "--out", str(out), "--no-progress",
                 "--mask", "none", "--max-bad-frames", "1", "--batch-size", "3"]) == 0
    disp = np.load(out / "disp.npy")
    assert np.isnan(disp[4]).all() and np.isfinite(np.delete(disp, 4, axis=0)).all()
    pairs = np.load(out / "pose_frames.npy").tolist()
    assert pairs == [[a, a + 1] for a in range(9) if a not in (3, 4)]  # no motion to or from frame 4
    assert np.isfinite(np.load(out / "poses.npy")).all()
    assert json.loads((out / "predict.json").read_text())["bad_frames"]["frames"] == [4]


# --------------------------------------------------------------------------- videos
def write_avi(path: Path, n: int = N, fps: float = 10.0) -> Path:
    vw = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, (W, H))
    assert vw.isOpened()
    for i in range(n):
        vw.write(frame_bgr(i))
    vw.release()
    return path


def jpeg_spans(data: bytes) -> list[tuple[int, int]]:
    """(start, end) of each JPEG (SOI .. EOI) inside an MJPEG file, in order."""
    spans, pos = [], 0
    while (s := data.find(b"\xff\xd8", pos)) >= 0:
        e = data.find(b"\xff\xd9", s) + 2
        spans.append((s, e))
        pos = e
    return spans


def close_to(image: np.ndarray, i: int) -> bool:
    return float(np.abs(image - frame_bgr(i)[..., ::-1] / 255.0).mean()) < 4 / 255


def test_truncated_video_skips_its_lost_tail(tmp_path, ckpt, capfd):
    full = write_avi(tmp_path / "full.avi")
    data = full.read_bytes()
    spans = jpeg_spans(data)
    assert len(spans) == N
    cut = tmp_path / "cut.avi"
    cut.write_bytes(data[: spans[N - 2][0] + 100])  # frame 18 cut inside its JPEG, 19 gone
    seq = open_sequence(str(cut), intrinsics="80,80,48,32")
    assert len(seq) == N and 19 in [p for p, _ in seq.known_bad_frames()]  # 18: found when it is read
    assert close_to(seq.frame(17).image, 17)
    with pytest.raises(ReconError, match="frame 18 of 20"):
        seq.frame(18)
    K = ["--intrinsics", "80,80,48,32"]
    code = main(run_args(cut, tmp_path / "o1", ckpt, *K))  # 2 of 20 > 5 %: stops, naming frame 18
    err = capfd.readouterr().err
    assert code == 2 and "2 of 20 frames are unusable" in err and "cut.avi" in err and "frame 18 of 20" in err
    assert not (tmp_path / "o1").exists()
    code = main(run_args(cut, tmp_path / "o2", ckpt, *K, "--on-bad-frame", "fail"))
    assert code == 2 and "frame 19 of 20 is not in the file" in capfd.readouterr().err  # known when opened
    assert main(run_args(cut, tmp_path / "o3", ckpt, *K, "--max-bad-frames", "2")) == 0
    s = json.loads((tmp_path / "o3" / "summary.json").read_text())
    assert s["input"]["bad_frames"]["frames"] == [18, 19] and s["input"]["frames_stated"] == N
    traj = tum(tmp_path / "o3" / "trajectory.txt")
    np.testing.assert_allclose(traj[:, 0], np.arange(N - 2) / 10.0, atol=1e-12)
    assert "constant frame rate" in s["timestamps"]


def test_undecodable_packet_in_the_middle_keeps_positions(tmp_path):
    data = bytearray(write_avi(tmp_path / "v.avi").read_bytes())
    s, e = jpeg_spans(bytes(data))[10]
    data[s:e] = bytes(e - s)  # frame 10's JPEG wiped: its packet does not decode
    bad = tmp_path / "bad.avi"
    bad.write_bytes(bytes(data))
    seq = open_sequence(str(bad), intrinsics="80,80,48,32")
    assert seq.known_bad_frames() == []  # its packet is there: found when read
    log = guard_frames(seq, BadFrameConfig())
    assert close_to(seq.frame(9).image, 9)
    with pytest.raises(SkippedFrame):
        seq.frame(10)
    assert log.positions == [10]
    for i in (9, 11, 12, 3, 15, 11):  # in order across the bad packet, then back and forth
        assert close_to(seq.frame(i).image, i), i
    np.testing.assert_allclose(seq.timestamps()[[9, 11]], [0.9, 1.1], atol=1e-9)


def write_vfr(path: Path, pts: list[int], fps: float = 30.0) -> Path:
    """A variable-frame-rate video: JPEG packets muxed as they are, each with its own PTS (in
    units of 1 / fps), through OpenCV's raw-video writer mode."""
    vw = cv2.VideoWriter(str(path), cv2.CAP_FFMPEG, cv2.VideoWriter_fourcc(*"MJPG"), fps, (W, H),
                         [cv2.VIDEOWRITER_PROP_RAW_VIDEO, 1])
    if not vw.isOpened():
        pytest.skip("this OpenCV build cannot mux raw MJPEG packets")
    for k, p in enumerate(pts):
        vw.set(cv2.VIDEOWRITER_PROP_PTS, p)
        vw.write(cv2.imencode(".jpg", frame_bgr(k))[1].reshape(1, -1))
    vw.release()
    return path


@pytest.mark.parametrize("suffix", [".mp4", ".mkv"])
def test_variable_frame_rate_uses_each_frames_own_time(tmp_path, suffix):
    pts = [0, 1, 2, 4, 5, 8, 9, 10, 11, 15, 16, 17]
    seq = open_sequence(str(write_vfr(tmp_path / f"vfr{suffix}", pts)), intrinsics="80,80,48,32")
    assert len(seq) == len(pts)  # mkv states duration x rate (18 frames): the sequence ends at the last frame
    np.testing.assert_allclose(seq.timestamps(), np.array(pts) / 30.0, atol=1e-3)  # mkv: 1 ms resolution
    assert seq.clock.startswith("variable frame rate") and seq.summary()["clock"] == seq.clock
    assert close_to(seq.frame(9).image, 9)
    assert seq.known_bad_frames() == []


def test_constant_frame_rate_clock_is_position_over_fps(tmp_path):
    seq = open_sequence(str(write_vfr(tmp_path / "cfr.mp4", list(range(8)))), intrinsics="80,80,48,32")
    assert seq.clock == "constant frame rate: position / 30 fps"
    np.testing.assert_array_equal(seq.timestamps(), np.arange(8) / 30.0)
