"""Peak memory of `recon run` against the sequence length: the memory curve of issue 28.

    .venv/bin/python benchmarks/memory.py                           # 500, 2000, 20000 frames + 1000 at 1080p
    .venv/bin/python benchmarks/memory.py --points 500 2000 --no-hd  # a shorter curve

Input: what a user without GT has, a long video. A short synthetic clip (``recon synth --format
video``, 320x256, 25 fps) is played forwards and backwards (ping-pong, so the camera path stays
continuous) into one mp4 of the longest length asked for (``cv2.VideoWriter``, mp4v); a point of
N frames runs ``--frames N`` on it. The 1920x1080 point is the same made from a 16:9 clip
(480x270) upscaled 4x as it is written (K scaled with it): the run decodes full HD frames and
crops / downscales them to 320x256 as they stream.

Each point is a fresh child process (``recon.cli.main``); its peak RSS is its own ``VmHWM`` from
``/proc/self/status``, read at its end; a thread samples ``VmRSS`` every second (the curve over
the run). Settings (``RUN_FLAGS``, the same at every point): the per-frame work is kept small
(DepthNet on keyframes only, every ``--stride``-th frame fused and recorded, no tracking, no GT
evaluation: the clip has none) while the memory path is the one of any run: every frame decoded,
PoseNet on every pair, the pose chain, the trajectory, fusion, depth PNGs + depth.npz, the
rerun recording, the consistency check. The demo weights (``recon/assets/demo.ckpt``).

Writes ``benchmarks/results/memory.json``: the command, the machine, the settings, and per point
the frames, seconds, peak RSS (MiB), active / allocated TSDF blocks, recording and depth.npz
sizes, and the RSS samples; plus the growth from the shortest to the longest 320x256 point
(MiB, %, and MiB per 1,000 frames).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
RESULTS = REPO / "benchmarks" / "results" / "memory.json"
FPS = 25.0
RUN_FLAGS = ["--stride", "10", "--depth-on-keyframes-only", "--tracking", "none", "--no-eval", "--no-progress",
             "--batch-size", "8", "--block-count", "400", "--tsdf-full", "evict"]

CHILD = r"""
import json, sys, threading, time
sys.path.insert(0, sys.argv[1])
import torch
torch.set_num_threads(1)
samples, t0, done = [], time.perf_counter(), threading.Event()
def rss():
    return next(int(l.split()[1]) for l in open("/proc/self/status") if l.startswith("VmRSS")) / 1024.0
def sample():
    while not done.wait(1.0):
        samples.append((round(time.perf_counter() - t0, 1), round(rss(), 1)))
threading.Thread(target=sample, daemon=True).start()
from recon.cli import main
code = main(sys.argv[2:])
done.set()
hwm = next(int(l.split()[1]) for l in open("/proc/self/status") if l.startswith("VmHWM")) / 1024.0
print("RESULT " + json.dumps({"exit": code, "seconds": round(time.perf_counter() - t0, 2),
                             "peak_rss_mib": round(hwm, 1), "rss_samples": samples}))
"""


def ping_pong(n: int, clip_frames: int) -> list[int]:
    """The clip frame shown at each of ``n`` positions: 0, 1, ..., m-1, m-2, ..., 1, 0, 1, ...
    (m = clip_frames), so consecutive positions are always neighbouring clip frames."""
    period = 2 * (clip_frames - 1)
    return [k if k < clip_frames else period - k for k in (i % period for i in range(n))]


def make_clip(folder: Path, size: str, frames: int) -> Path:
    """A synthetic video clip (``recon synth --format video``) in ``folder``: clip.mp4 + K.txt."""
    if not (folder / "clip.mp4").is_file():
        subprocess.run([sys.executable, "-m", "recon", "synth", "--out", str(folder), "--format", "video",
                        "--frames", str(frames), "--size", size, "--no-progress", "--overwrite"],
                       cwd=REPO, check=True, stdout=subprocess.DEVNULL)
    return folder


def make_long_video(clip: Path, out: Path, n: int, upscale: int = 1) -> Path:
    """``out``/long.mp4 of ``n`` frames: the clip ping-ponged (``ping_pong``), each frame upscaled
    ``upscale`` times (cubic); ``out``/K.txt: the clip's K scaled with it."""
    import cv2
    import numpy as np

    out.mkdir(parents=True, exist_ok=True)
    cap = cv2.VideoCapture(str(clip / "clip.mp4"))
    frames = []
    while True:
        ok, f = cap.read()
        if not ok:
            break
        frames.append(f if upscale == 1 else cv2.resize(f, None, fx=upscale, fy=upscale,
                                                         interpolation=cv2.INTER_CUBIC))
    cap.release()
    h, w = frames[0].shape[:2]
    writer = cv2.VideoWriter(str(out / "long.mp4"), cv2.VideoWriter_fourcc(*"mp4v"), FPS, (w, h))
    for k in ping_pong(n, len(frames)):
        writer.write(frames[k])
    writer.release()
    K = np.loadtxt(clip / "K.txt")
    K[:2] *= upscale
    np.savetxt(out / "K.txt", K)
    return out / "long.mp4"


def run_point(video: Path, frames: int, out: Path, label: str) -> dict:
    """One ``recon run`` of the first ``frames`` frames of ``video`` in a fresh process."""
    args = ["run", "--sequence", str(video), "--frames", str(frames), "--out", str(out), "--overwrite", *RUN_FLAGS]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.run([sys.executable, "-c", CHILD, str(REPO), *args], cwd=REPO, env=env,
                          capture_output=True, text=True)
    line = next((l for l in proc.stdout.splitlines() if l.startswith("RESULT ")), None)
    if proc.returncode != 0 or line is None:
        raise SystemExit(f"{label}: the run failed (exit {proc.returncode}):\n{proc.stderr[-3000:]}")
    res = json.loads(line[len("RESULT "):])
    summary = json.loads((out / "summary.json").read_text())
    fusion = summary["fusion"]
    point = {"label": label, "frames": summary["frames"], "size_input": summary["input"].get("size"),
             "size_working": summary["size"], "keyframes": summary["keyframes"], "seconds": res["seconds"],
             "peak_rss_mib": res["peak_rss_mib"], "tsdf_active_blocks": fusion["active_blocks"],
             "tsdf_allocated_blocks": fusion.get("allocated_blocks"), "tsdf_block_count": fusion["block_count"],
             "recording_mb": round((out / "recording.rrd").stat().st_size / 1e6, 2),
             "depth_npz_mb": round((out / "depth.npz").stat().st_size / 1e6, 2),
             "rss_samples": res["rss_samples"]}
    print(f"{label}: {point['frames']} frames in {point['seconds']:.0f} s, peak RSS {point['peak_rss_mib']:.0f} MiB, "
          f"{point['tsdf_active_blocks']} TSDF blocks", flush=True)
    return point


def _machine() -> dict:
    cpu = next((l.split(":", 1)[1].strip() for l in open("/proc/cpuinfo") if l.startswith("model name")), "?")
    return {"cpu": cpu, "cores": os.cpu_count(), "torch_threads": 1, "python": platform.python_version(),
            "loadavg_at_start": [round(x, 2) for x in os.getloadavg()]}


def growth(points: list[dict]) -> dict | None:
    """Peak RSS from the shortest to the longest point: MiB, percent, MiB per 1,000 frames."""
    if len(points) < 2:
        return None
    a, b = min(points, key=lambda p: p["frames"]), max(points, key=lambda p: p["frames"])
    d = b["peak_rss_mib"] - a["peak_rss_mib"]
    return {"from_frames": a["frames"], "to_frames": b["frames"], "mib": round(d, 1),
            "percent": round(100.0 * d / a["peak_rss_mib"], 2),
            "mib_per_1000_frames": round(1000.0 * d / (b["frames"] - a["frames"]), 3)}


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--points", type=int, nargs="+", default=[500, 2000, 20000], help="frame counts at 320x256")
    p.add_argument("--hd-frames", type=int, default=1000, help="frames of the 1920x1080 point")
    p.add_argument("--no-hd", action="store_true", help="leave out the 1920x1080 point")
    p.add_argument("--work", default=None, help="folder for the videos and outputs (default: a temporary one)")
    p.add_argument("--out", default=str(RESULTS))
    a = p.parse_args(argv)
    work = Path(a.work) if a.work else Path(tempfile.mkdtemp(prefix="recon-memory-"))
    args = list(argv if argv is not None else sys.argv[1:])
    if a.work:  # no machine paths in the results
        args = ["SCRATCH" if x == a.work else x for x in args]
    result = {"command": " ".join(["python", "benchmarks/memory.py", *args]),
              "machine": _machine(), "run_flags": RUN_FLAGS,
              "input": "a 100-frame synthetic clip (recon synth --format video, abdomen) ping-ponged into one "
                       "long mp4v video at 25 fps; relative scale, no GT; demo weights",
              "settings_note": "DepthNet on keyframes only (stride 10), no tracking, no evaluation: the per-frame "
                               "work is small, the memory path is that of any run (every frame decoded, PoseNet on "
                               "every pair, fusion, depth files, recording, consistency)",
              "points": []}
    try:
        clip = make_clip(work / "clip", "320x256", 100)
        video = make_long_video(clip, work / "long", max(a.points))
        for n in sorted(a.points):
            result["points"].append(run_point(video, n, work / f"out-{n}", f"320x256 x {n}"))
            _write(a.out, result)
        result["growth_320x256"] = growth(result["points"])
        if not a.no_hd:
            hd_clip = make_clip(work / "clip-hd", "480x270", 100)
            hd = make_long_video(hd_clip, work / "long-hd", a.hd_frames, upscale=4)
            result["points"].append(run_point(hd, a.hd_frames, work / "out-hd", f"1920x1080 x {a.hd_frames}"))
        result["loadavg_at_end"] = [round(x, 2) for x in os.getloadavg()]
        _write(a.out, result)
    finally:
        if not a.work:
            shutil.rmtree(work, ignore_errors=True)


def _write(path: str, result: dict) -> None:
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Path(path).write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
