"""The bad-input battery (issue 15): every case exits with status 2 and ONE stderr line that names
the file or value and says what to do, prints no traceback and writes nothing. Then the
valid-input controls that must keep working, the CLI's own behaviour (bare ``recon``, a closed
pipe, Ctrl-C) and kill tests: SIGKILL at a few points of ``run`` and ``train`` leaves no temp
files once the next run has finished.

Everything runs on a 4-frame 64x64 synthetic sequence and a width-0.25 checkpoint.
"""

from __future__ import annotations

import json
import os
import pickle
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from recon.cli import main
from recon.io import is_atomic_temp

REPO = Path(__file__).resolve().parent.parent
CONFIGS = REPO / "configs"
S = 64  # frame width and height


class _Evil:
    """Unpickling this would call os.system (a raw-pickle 'checkpoint')."""

    def __reduce__(self):
        return (os.system, ("echo pwned",))


@pytest.fixture(scope="module")
def env(tmp_path_factory) -> dict:
    """Data root with a good sequence and broken copies, a tiny checkpoint, files to misuse."""
    import torch

    from nets import NetConfig, Networks
    from recon.checkpoints import save_checkpoint
    from recon.synth import SynthConfig, generate

    root = tmp_path_factory.mktemp("bad")
    data = root / "data"
    good = generate(SynthConfig(frames=4, width=S, height=S, seed=5), data / "synthetic" / "good", progress=False)
    frames = good / "image_02" / "data"

    def broken(name: str, rel: str, mutate) -> None:
        copy = data / "synthetic" / name
        shutil.copytree(good, copy)
        p = copy / rel
        p.write_bytes(mutate(p.read_bytes()))

    broken("trunc_png", "image_02/data/0000000003.png", lambda b: b[: len(b) // 2])
    broken("bad_tiff", "image_02/data/groundtruth/scene_points000002.tiff", lambda b: b[:200] + b"\0" * 64)

    def scaled_pose(raw: bytes) -> bytes:
        d = json.loads(raw)
        pose = np.array(d["camera-pose"])
        pose[:3, :3] *= 2.0  # det 8: invertible, but not a rotation
        d["camera-pose"] = pose.tolist()
        return json.dumps(d).encode()

    broken("scaled_pose", "image_02/data/frame_data/frame_data000002.json", scaled_pose)
    jpgs = root / "jpgs"  # a plain image folder with one truncated JPEG among good ones
    jpgs.mkdir()
    for i in range(4):
        cv2.imwrite(str(jpgs / f"{i:04d}.jpg"), cv2.imread(str(frames / f"{i + 1:010d}.png")))
    b = (jpgs / "0002.jpg").read_bytes()
    (jpgs / "0002.jpg").write_bytes(b[: len(b) // 2])

    torch.manual_seed(0)
    ckpt = save_checkpoint(root / "tiny.ckpt", Networks(NetConfig(width=0.25, use_af=False, use_of=False)),
                           {"data": {"width": S, "height": S}})
    (root / "evil.pth").write_bytes(pickle.dumps({"state": _Evil()}))
    (root / "a_file").write_text("not a folder")
    (root / "self.yaml").write_text("base: self.yaml\nname: loop\n")
    masks = root / "masks"  # --mask files that must be refused
    masks.mkdir()
    cv2.imwrite(str(masks / "small.png"), np.full((S // 2, S // 2), 255, np.uint8))
    cv2.imwrite(str(masks / "black.png"), np.zeros((S, S), np.uint8))
    (masks / "text.png").write_text("not an image\n")
    (root / "bad_fit.yaml").write_text("fit: stretch\n")
    (root / "bad_limit.yaml").write_text('bad_frames:\n  max_bad_frames: "-2"\n')
    from recon.data import open_sequence

    seq = open_sequence(str(good))
    np.save(root / "pred_depth.npy", np.stack([seq.frame(i).depth * 1.1 for i in range(len(seq))]))
    np.save(root / "pred_poses.npy", np.stack([seq.frame(i).T_world_cam for i in range(len(seq))]))
    if os.geteuid() == 0:  # root writes into chmod-555 folders; /sys refuses new files even to root
        unwritable = Path("/sys/kernel")
    else:
        unwritable = root / "read_only"
        unwritable.mkdir()
        unwritable.chmod(0o555)
    foreign = root / "foreign"  # somebody's folder: recon must not write into it without --overwrite
    foreign.mkdir()
    (foreign / "notes.txt").write_text("not recon's\n")
    return {"root": root, "data": data, "ckpt": ckpt, "jpgs": jpgs, "unwritable": unwritable}


def tiny_train(env, *extra: str) -> list[str]:
    return ["train", "--config", str(CONFIGS / "stage1.yaml"), f"data.train=[{env['data']}/synthetic/good]",
            f"data.width={S}", f"data.height={S}", "data.batch_size=2", "data.num_workers=0", "nets.width=0.25",
            "init.imagenet=none", "device.device=cpu", "device.precision=fp32", "device.channels_last=false",
            "device.threads=1", "log.progress=false", "log.every_steps=1", *extra]


def _cases(env) -> list[tuple[str, list[str], list[str]]]:
    """(id, argv, substrings the one error line must hold: the culprit and the fix)."""
    R, D, ck, uw = env["root"], str(env["data"]), str(env["ckpt"]), env["unwritable"]
    afile = R / "a_file"
    oracle = ["run", "--data-root", D, "--sequence", "synthetic/good", "--no-progress", "--no-recording",
              "--depth-source", "gt", "--pose-source", "gt", "--out", str(R / "w" / "run")]
    run_net = ["run", "--data-root", D, "--sequence", "synthetic/good", "--no-progress", "--weights", ck]
    pred = ["predict", "--weights", ck, "--input", f"{D}/synthetic/good", "--no-progress"]
    mesh = f"{D}/synthetic/good/gt_mesh.ply"
    ev_depth = ["eval-depth", "--pred", str(R / "pred_depth.npy"), "--gt", "synthetic/good", "--data-root", D]
    ev_pose = ["eval-pose", "--pred", str(R / "pred_poses.npy"), "--gt", "synthetic/good", "--data-root", D]
    info = ["info", "--check", "--data-root", D, "--sequence"]
    adapt = ["adapt", "--data-root", D, "--sequence", "synthetic/good", "--weights", ck, "--no-progress",
             "--out", str(R / "w" / "a.ckpt")]
    M = R / "masks"
    return [
        # --mask files
        ("mask_missing", oracle + ["--mask", str(M / "nope.png")], ["nope.png", "mask file not found", "--mask auto"]),
        ("mask_wrong_size", oracle + ["--mask", str(M / "small.png")], ["small.png", "32x32", f"{S}x{S}"]),
        ("mask_all_black", oracle + ["--mask", str(M / "black.png")], ["black.png", "every pixel is zero"]),
        ("mask_not_an_image", oracle + ["--mask", str(M / "text.png")], ["text.png", "not a readable image", "PNG"]),
        ("predict_mask_wrong_size", pred + ["--out", str(R / "w" / "p"), "--mask", str(M / "small.png")],
         ["small.png", "32x32"]),
        ("adapt_mask_all_black", adapt + ["--mask", str(M / "black.png")], ["black.png", "every pixel is zero"]),
        # adaptation settings
        ("run_adapt_steps_0", run_net + ["--out", str(R / "w" / "run"), "--adapt", "--adapt-steps", "0"],
         ["--adapt-steps 0", ">= 1"]),
        ("run_adapt_minutes_negative", run_net + ["--out", str(R / "w" / "run"), "--adapt", "--adapt-minutes", "-1"],
         ["--adapt-minutes -1", "positive"]),
        ("adapt_steps_negative", adapt + ["--adapt-steps", "-5"], ["--adapt-steps -5", ">= 1"]),
        ("adapt_minutes_0", adapt + ["--adapt-minutes", "0"], ["--adapt-minutes 0", "positive"]),
        ("adapt_lr_0", adapt + ["--adapt-lr", "0"], ["--adapt-lr 0", "positive"]),
        ("adapt_batch_size_0", adapt + ["--adapt-batch-size", "0"], ["--adapt-batch-size 0", ">= 1"]),
        ("adapt_holdout_1", adapt + ["--adapt-holdout", "1"], ["--adapt-holdout 1", ">= 2"]),
        ("adapt_holdout_leaves_no_training", adapt + ["--frames", "3", "--adapt-holdout", "2"],
         ["--adapt-holdout 2", "no training frames", "larger --adapt-holdout"]),
        # --fit
        ("run_fit_bad", run_net + ["--out", str(R / "w" / "run"), "--fit", "stretch"], ["stretch", "crop", "pad"]),
        ("predict_fit_bad", pred + ["--out", str(R / "w" / "p"), "--fit", "squash"], ["squash", "crop", "pad"]),
        ("adapt_fit_bad", adapt + ["--fit", "none"], ["'none'", "crop", "pad"]),
        ("run_fit_bad_yaml", ["run", "--config", str(R / "bad_fit.yaml")] + oracle[1:], ["'fit'", "stretch", "crop, pad"]),
        # --on-bad-frame, --max-bad-frames
        ("run_on_bad_frame_bad", oracle + ["--on-bad-frame", "ignore"], ["ignore", "skip", "fail"]),
        ("predict_on_bad_frame_bad", pred + ["--out", str(R / "w" / "p"), "--on-bad-frame", "drop"], ["drop", "skip"]),
        ("info_on_bad_frame_bad", info + ["synthetic/good", "--on-bad-frame", "SKIP"], ["SKIP", "skip", "fail"]),
        ("adapt_on_bad_frame_bad", adapt + ["--on-bad-frame", "retry"], ["retry", "skip", "fail"]),
        ("run_max_bad_frames_negative", oracle + ["--max-bad-frames", "-1"], ["--max-bad-frames '-1'", "N >= 0"]),
        ("run_max_bad_frames_share_over_100", oracle + ["--max-bad-frames", "150%"], ["'150%'", "0 <= X <= 100"]),
        ("predict_max_bad_frames_text", pred + ["--out", str(R / "w" / "p"), "--max-bad-frames", "some"],
         ["'some'", "e.g. 5%"]),
        ("info_max_bad_frames_fraction", info + ["synthetic/good", "--max-bad-frames", "0.5"], ["'0.5'", "X%"]),
        ("run_max_bad_frames_yaml", ["run", "--config", str(R / "bad_limit.yaml")] + oracle[1:],
         ["--max-bad-frames '-2'", "N >= 0"]),
        ("truncated_png_info_over_limit", info + ["synthetic/trunc_png", "--max-bad-frames", "0"],
         ["1 of 4 frames are unusable", "--max-bad-frames 0", "0000000003.png"]),
        ("truncated_png_info_fail", info + ["synthetic/trunc_png", "--on-bad-frame", "fail"],
         ["0000000003.png", "--on-bad-frame fail"]),

        # files that must not be accepted
        ("truncated_jpeg_predict", pred[:3] + ["--input", str(env["jpgs"]), "--no-progress", "--out", str(R / "w" / "p")],
         ["0002.jpg", "re-export or delete"]),
        ("truncated_jpeg_info", ["info", "--check", "--sequence", str(env["jpgs"]), "--intrinsics", "50,50,32,32"],
         ["0002.jpg", "re-export or delete"]),
        ("truncated_png_info", info + ["synthetic/trunc_png"], ["0000000003.png", "corrupt or truncated"]),
        ("corrupt_tiff_info", info + ["synthetic/bad_tiff"], ["scene_points000002.tiff", "restore"]),
        ("scaled_camera_pose", info + ["synthetic/scaled_pose"], ["frame_data000002.json", "not a rotation", "restore"]),
        ("raw_pickle", pred[:1] + ["--weights", str(R / "evil.pth"), "--input", f"{D}/synthetic/good",
                                   "--out", str(R / "w" / "p")], ["evil.pth", "refused: would run code"]),
        # numbers
        ("predict_pose_scale_nan", pred + ["--out", str(R / "w" / "p"), "--pose-scale", "nan"], ["--pose-scale nan", "finite"]),
        ("predict_batch_size_0", pred + ["--out", str(R / "w" / "p"), "--batch-size", "0"], ["--batch-size 0", ">= 1"]),
        ("predict_size_0x0", pred + ["--out", str(R / "w" / "p"), "--size", "0x0"], ["--size 0x0", "multiples of 32"]),
        ("run_size_0x0", run_net + ["--out", str(R / "w" / "run"), "--size", "0x0"], ["--size 0x0", "multiples of 32"]),
        ("run_min_weight_nan", oracle + ["--min-weight", "nan"], ["--min-weight nan", "finite"]),
        ("run_min_weight_negative", oracle + ["--min-weight", "-1"], ["--min-weight -1", ">= 0"]),
        ("run_voxel_size_nan", oracle + ["--voxel-size", "nan"], ["--voxel-size nan", "finite"]),
        ("run_voxel_size_0", oracle + ["--voxel-size", "0"], ["--voxel-size 0", "positive"]),
        ("run_appearance_every_0", oracle + ["--appearance-every", "0"], ["--appearance-every 0", ">= 1"]),
        ("run_frames_0", oracle + ["--frames", "0"], ["--frames 0", ">= 1"]),
        ("run_jpeg_quality_101", oracle + ["--jpeg-quality", "101"], ["--jpeg-quality 101", "1-100"]),
        ("run_fps_inf", oracle + ["--fps", "inf"], ["--fps inf", "finite"]),
        # stereo input (issue 30)
        ("run_right_and_stereo", oracle + ["--right", D, "--stereo", "side-by-side", "--stereo-calib", str(afile)],
         ["--right", "--stereo side-by-side", "use one of them"]),
        ("run_right_without_calib", oracle + ["--right", D], ["--right needs --stereo-calib FILE"]),
        ("info_stereo_calib_missing", ["info", "--data-root", D, "--sequence", "synthetic/good", "--right",
                                       f"{D}/synthetic/good/image_02/data", "--stereo-calib", str(R / "nope.yaml")],
         ["nope.yaml", "stereo calibration file not found"]),
        ("train_batch_size_negative", tiny_train(env, "data.batch_size=-4", "--out", str(R / "w" / "t")),
         ["data.batch_size -4", ">= 1"]),
        ("train_lr_nan", tiny_train(env, "optim.lr=nan", "--out", str(R / "w" / "t")), ["optim.lr", "finite"]),
        ("train_lr_negative", tiny_train(env, "optim.lr=-0.1", "--out", str(R / "w" / "t")), ["optim.lr -0.1", "positive"]),
        ("train_base_names_itself", ["train", "--config", str(R / "self.yaml"), "--out", str(R / "w" / "t")],
         ["self.yaml", "loops"]),
        ("pointcloud_tau_negative", ["eval-pointcloud", "--pred", mesh, "--gt", mesh, "--tau", "-1"], ["--tau -1", "positive"]),
        ("pointcloud_samples_0", ["eval-pointcloud", "--pred", mesh, "--gt", mesh, "--samples", "0"], ["--samples 0", ">= 1"]),
        ("pose_t_max_diff_nan", ev_pose + ["--t-max-diff", "nan"], ["--t-max-diff nan", "finite"]),
        ("synth_frames_0", ["synth", "--out", str(R / "w" / "s"), "--frames", "0"], ["--frames 0"]),
        # output paths
        ("run_out_is_file", oracle[:-1] + [str(afile)], [str(afile), "not a folder"]),
        ("run_out_under_file", oracle[:-1] + [str(afile / "sub")], [str(afile), "is a file"]),
        ("run_out_unwritable", oracle[:-1] + [str(uw / "recon-out")], [str(uw), "writable"]),
        ("predict_out_is_file", pred + ["--out", str(afile)], [str(afile), "not a folder"]),
        ("predict_out_under_file", pred + ["--out", str(afile / "sub")], [str(afile), "is a file"]),
        ("predict_out_unwritable", pred + ["--out", str(uw / "recon-out")], [str(uw), "writable"]),
        ("train_out_is_file", tiny_train(env, "--out", str(afile)), [str(afile), "not a folder"]),
        ("train_out_under_file", tiny_train(env, "--out", str(afile / "sub")), [str(afile), "is a file"]),
        ("train_out_unwritable", tiny_train(env, "--out", str(uw / "recon-out")), [str(uw), "writable"]),
        ("eval_depth_json_is_folder", ev_depth + ["--json", str(R)], ["--json", "is a folder", "result.json"]),
        ("eval_depth_json_unwritable", ev_depth + ["--json", str(uw / "r.json")], [str(uw), "writable"]),
        ("eval_pose_plot_unwritable", ev_pose + ["--plot", str(uw / "t.png")], ["--plot", "writable"]),
        ("synth_out_is_file", ["synth", "--out", str(afile), "--frames", "2"], [str(afile), "not a folder"]),
        ("export_gt_out_is_folder", ["export-gt", "--sequence", "synthetic/good", "--data-root", D, "--out", str(R)],
         [str(R), ".npz"]),
        # argparse: one line instead of a usage block
        ("unknown_flag", ["run", "--frobnicate"], ["--frobnicate", "recon run --help"]),
        ("missing_required", ["predict", "--weights", ck], ["--input", "recon predict --help"]),
        ("bad_choice", ["run", "--device", "tpu"], ["tpu", "recon run --help"]),
        ("bad_engine", ["run", "--engine", "tensorrt"], ["tensorrt", "recon run --help"]),
        ("predict_bad_engine", pred + ["--out", str(R / "w" / "p"), "--engine", "tensorrt"],
         ["tensorrt", "recon predict --help"]),
        ("mesh_units_cm", oracle + ["--mesh-units", "cm"], ["cm", "recon run --help"]),
        ("stereo_layout_bad", oracle + ["--stereo", "left-right"], ["left-right", "recon run --help"]),
        # the overwrite policy: a folder holding files recon did not write is left alone
        ("run_into_a_foreign_folder", oracle[:-1] + [str(R / "foreign")], [str(R / "foreign"), "--overwrite"]),
        ("synth_into_a_foreign_folder", ["synth", "--out", str(R / "foreign"), "--frames", "2", "--no-progress"],
         [str(R / "foreign"), "--overwrite"]),
    ]


def _tree(root: Path) -> set[str]:
    return {str(p.relative_to(root)) for p in root.rglob("*")}


def test_bad_input_battery(env, capfd, monkeypatch):
    """Each case: exit 2, one stderr line with the culprit and the fix, no traceback, nothing written."""
    monkeypatch.setenv("RECON_CACHE", str(env["root"] / "cache"))  # an adaptation's cache would show as written
    failures = []
    for name, argv, needles in _cases(env):
        before = _tree(env["root"])
        try:
            code = main(argv)
        except SystemExit as exc:  # argparse exits
            code = exc.code
        err = capfd.readouterr().err
        lines = [ln for ln in err.splitlines() if ln.strip()]
        written = _tree(env["root"]) - before
        problems = []
        if code != 2:
            problems.append(f"exit {code}")
        if len(lines) != 1:
            problems.append(f"{len(lines)} stderr lines")
        if "Traceback" in err:
            problems.append("traceback")
        problems += [f"no {n!r}" for n in needles if n not in err]
        if written:
            problems.append(f"wrote {sorted(written)[:3]}")
        if problems:
            failures.append(f"{name}: {', '.join(problems)}: {err.strip()[-300:]}")
    assert not failures, "\n".join(failures)


def test_overrides_on_both_sides_of_options(env, tmp_path, capfd):
    """KEY=VALUE overrides after --out are overrides too (here the later one makes the config invalid)."""
    code = main(tiny_train(env)[:3] + ["data.batch_size=2", "--out", str(tmp_path / "t"), "data.batch_size=-1"])
    assert code == 2 and "data.batch_size -1" in capfd.readouterr().err


# --------------------------------------------------------------------------- valid inputs still work
def test_valid_controls_still_work(env, tmp_path, capfd):
    """16-bit PNG frames, a unicode + space path, a symlinked frame and --frames far beyond the length."""
    src = env["data"] / "synthetic" / "good"
    seq = tmp_path / "dätä with späce" / "seq 1"  # a non-ASCII sequence *name*: see the next test
    shutil.copytree(src, seq)
    frames = seq / "image_02" / "data"
    for p in sorted(frames.glob("*.png"))[:2]:  # two frames as 16-bit PNG
        img = cv2.imread(str(p))
        cv2.imwrite(str(p), img.astype(np.uint16) * 257)
    last = sorted(frames.glob("*.png"))[-1]
    (tmp_path / "elsewhere.png").write_bytes(last.read_bytes())
    last.unlink()
    last.symlink_to(tmp_path / "elsewhere.png")
    out = tmp_path / "out ü"
    code = main(["run", "--sequence", str(seq), "--out", str(out), "--depth-source", "gt", "--pose-source", "gt",
                 "--frames", "1000000", "--no-progress", "--no-recording", "--no-eval"])
    err = capfd.readouterr().err
    assert code == 0, err
    assert (out / "mesh.ply").is_file() and json.loads((out / "summary.json").read_text())["frames"] == 4
    from recon.data.images import read_rgb

    first = sorted(frames.glob("*.png"))[0]
    assert cv2.imread(str(first), cv2.IMREAD_UNCHANGED).dtype == np.uint16
    np.testing.assert_allclose(read_rgb(first), cv2.imread(str(first))[..., ::-1] / 255.0, atol=1e-6)
    assert main(["info", "--check", "--sequence", str(seq)]) == 0


def test_non_ascii_sequence_name(env, tmp_path):
    import trimesh

    seq = tmp_path / "séq"
    shutil.copytree(env["data"] / "synthetic" / "good", seq)
    assert main(["run", "--sequence", str(seq), "--out", str(tmp_path / "o"), "--depth-source", "gt",
                 "--pose-source", "gt", "--no-progress", "--no-recording", "--no-eval", "--debug"]) == 0
    header = (tmp_path / "o" / "mesh.ply").read_bytes()[:400]
    assert b"s\\xe9q" in header  # the name, escaped into the ASCII header
    assert len(trimesh.load(tmp_path / "o" / "mesh.ply", process=False).faces) > 0


# --------------------------------------------------------------------------- the CLI itself
def _recon(*args: str, **kw) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "recon", *args], cwd=kw.pop("cwd", REPO), text=True, **kw)


def test_bare_recon_prints_help_and_runs_nothing(tmp_path):
    p = _recon(cwd=tmp_path, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    out, err = p.communicate(timeout=60)
    assert p.returncode == 0 and "usage: recon" in out and "run" in out and err == ""
    assert list(tmp_path.iterdir()) == []  # no ./data, no ./outputs
    assert "recon run" in (REPO / "Makefile").read_text()  # `make demo` still runs the demo explicitly


def test_closed_pipe_and_ctrl_c_are_quiet(env):
    p = _recon("eval-depth", "--pred", str(env["root"] / "pred_depth.npy"), "--gt", "synthetic/good",
               "--data-root", str(env["data"]), stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    p.stdout.close()  # a `| head` that went away before the table
    err = p.stderr.read()
    p.wait(60)
    assert err == "" and p.returncode == 141
    p = _recon("run", "--sequence", "synthetic/good", "--data-root", str(env["data"]), "--out",
               str(env["root"] / "w" / "int"), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    time.sleep(0.8)  # start-up: importing torch / Open3D
    p.send_signal(signal.SIGINT)
    err = p.communicate(timeout=60)[1]
    # 130 from main, or -SIGINT when the interrupted import leaves the interpreter to end by the signal
    assert p.returncode in (130, -signal.SIGINT), (p.returncode, err)
    assert err.strip().endswith("interrupted") and len(err.strip().splitlines()) == 1, err
    shutil.rmtree(env["root"] / "w", ignore_errors=True)


# --------------------------------------------------------------------------- kills
def _temps(folder: Path) -> list[str]:
    return sorted(str(p.relative_to(folder)) for p in folder.rglob(".*")
                  if is_atomic_temp(p.name) or p.name.startswith(".recon-partial-") or p.name == ".lock")


def _kill_when(proc: subprocess.Popen, ready, timeout: float = 60) -> None:
    deadline = time.time() + timeout
    while time.time() < deadline and proc.poll() is None and not ready():
        time.sleep(0.005)
    assert proc.poll() is None, "finished before it could be killed"
    proc.send_signal(signal.SIGKILL)
    proc.wait(10)


def test_killed_runs_leave_no_temp_files_after_the_next_run(env, tmp_path):
    out = tmp_path / "run"
    args = ["run", "--sequence", "synthetic/good", "--data-root", str(env["data"]), "--out", str(out),
            "--depth-source", "gt", "--pose-source", "gt", "--no-progress", "--batch-size", "1"]
    for ready in (lambda: any(out.glob(".recon-partial-*")), lambda: any(out.glob(".recon-partial-*/depth/*.png"))):
        _kill_when(_recon(*args, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL), ready)
        assert not (out / "mesh.ply").exists()
    assert main(args + ["--no-recording"]) == 0
    assert _temps(out) == [] and (out / "mesh.ply").is_file()


def test_killed_training_leaves_no_temp_files_and_no_stale_metrics(env, tmp_path):
    run = tmp_path / "run"
    args = tiny_train(env, "stages.0.max_steps=3", "checkpoint.every_steps=1000", "--out", str(run), "--no-progress")
    # killed after its first log record, before any checkpoint: the redo starts metrics.jsonl afresh
    proc = _recon(*args, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    _kill_when(proc, lambda: (run / "metrics.jsonl").is_file() and (run / "metrics.jsonl").stat().st_size > 0)
    assert not (run / "latest.ckpt").exists()
    (run / ".latest.ckpt.k1ll3d_x.ckpt").write_bytes(b"PK\x03\x04 cut by a kill")  # as a kill mid-write leaves
    args = [a if a != "stages.0.max_steps=3" else "stages.0.max_steps=2" for a in args]
    assert main(args) == 0
    steps = [json.loads(ln)["step"] for ln in (run / "metrics.jsonl").read_text().splitlines()
             if "loss" in json.loads(ln)]
    assert steps == [1, 2]
    assert _temps(run) == []


def test_second_training_in_one_run_folder_is_refused(env, tmp_path, capfd):
    run = tmp_path / "run"
    run.mkdir()
    import fcntl

    with open(run / ".lock", "w") as held:  # another live `recon train` holds the run folder
        fcntl.flock(held, fcntl.LOCK_EX)
        held.write("4242 recon train\n")
        held.flush()
        code = main(tiny_train(env, "stages.0.max_steps=1", "--out", str(run)))
    err = capfd.readouterr().err
    assert code == 2 and "pid 4242" in err and "another recon train" in err
    assert sorted(p.name for p in run.iterdir() if p.name != ".lock") == []
