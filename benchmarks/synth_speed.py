"""Speed of the synthetic generator (``recon.synth``) at 320x256.

For each scene x lighting: rendering frames/s (ray cast + shading + noise + quantisation, no
file output; median over --repeats passes of --frames frames, each pass after the scene is set
up), the one-off set-up time (mesh, BVH, first frame), and as the baseline measured in the same
run the bare Open3D ``cast_rays`` of the same camera rays (the floor any shading adds to).
Writing is timed separately per frame (PNG encode+write, float TIFF encode+write), and the whole
``generate`` of the default 60-frame sequence end to end. The machine's load average is recorded
because the cores may be shared.

    .venv/bin/python benchmarks/synth_speed.py [--frames 30] [--repeats 3] [--size 320x256]
        [--out benchmarks/results/synth_speed.json]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from recon.synth import SynthConfig, SyntheticScene, generate, parse_synth_size  # noqa: E402


def machine() -> dict:
    return {"platform": platform.platform(), "python": platform.python_version(), "cpu_count": os.cpu_count(),
            "processor": platform.processor(), "load_average_1_5_15": list(os.getloadavg())}


def render_rate(cfg: SynthConfig, repeats: int) -> dict:
    import open3d as o3d

    from recon.synth.render import rows_times

    rates, cpu_ms, setups, cast_only, cast_cpu_ms = [], [], [], [], []
    for _ in range(repeats):
        t0 = time.perf_counter()
        frames = SyntheticScene(cfg).frames()
        next(frames)  # frame 0 includes building the renderer (texture at vertices, BVH)
        setups.append(time.perf_counter() - t0)
        t0, c0 = time.perf_counter(), time.process_time()
        for _ in frames:
            pass
        rates.append((cfg.frames - 1) / (time.perf_counter() - t0))
        cpu_ms.append((time.process_time() - c0) / (cfg.frames - 1) * 1000)
    # baseline: bare ray casting of the same rays, same scene
    from recon.synth.render import Renderer
    from recon.synth.texture import PALETTES, SolidTexture

    scene = SyntheticScene(cfg)
    mesh, poses = scene.mesh, scene.poses
    r = Renderer(mesh, SolidTexture(cfg.seed, PALETTES[cfg.scene]), cfg.K, cfg.width, cfg.height)
    rays = []
    for T in poses:
        ray = np.empty((cfg.width * cfg.height, 6), np.float32)
        ray[:, :3] = T[:3, 3]
        ray[:, 3:] = rows_times(r.dirs_cam32, T[:3, :3].T.astype(np.float32))
        rays.append(o3d.core.Tensor(ray))
    r.scene.cast_rays(rays[0])
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        for ray in rays:
            r.scene.cast_rays(ray)
        cast_only.append(len(rays) / (time.perf_counter() - t0))
        cast_cpu_ms.append((time.process_time() - c0) / len(rays) * 1000)
    return {"render_frames_per_s_median": statistics.median(rates), "render_frames_per_s_all": rates,
            # CPU time of this process (all threads) per frame: less sensitive to other load
            "render_cpu_ms_per_frame_median": statistics.median(cpu_ms),
            "setup_s_median": statistics.median(setups),
            "baseline_open3d_cast_rays_only_cpu_ms_per_frame_median": statistics.median(cast_cpu_ms),
            "baseline_open3d_cast_rays_only_frames_per_s_median": statistics.median(cast_only)}


def write_costs(cfg: SynthConfig, repeats: int) -> dict:
    import cv2

    from recon.synth.writer import _tiff_bytes

    frames = SyntheticScene(SynthConfig(**{**cfg.__dict__, "frames": 10})).frames()
    out = [(fr.left, fr.hit.points) for fr in frames]
    png, tiff = [], []
    with tempfile.TemporaryDirectory() as tmp:
        for _ in range(repeats):
            t0 = time.perf_counter()
            for k, (left, _) in enumerate(out):
                cv2.imwrite(os.path.join(tmp, f"{k}.png"), left[..., ::-1])
            png.append((time.perf_counter() - t0) / len(out) * 1000)
            t0 = time.perf_counter()
            for k, (_, pts) in enumerate(out):
                Path(tmp, f"{k}.tiff").write_bytes(_tiff_bytes(pts))
            tiff.append((time.perf_counter() - t0) / len(out) * 1000)
    return {"png_ms_per_frame_median": statistics.median(png), "tiff_ms_per_frame_median": statistics.median(tiff)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=30, help="frames rendered per timed pass")
    ap.add_argument("--repeats", type=int, default=3, help="timed passes; the median is reported")
    ap.add_argument("--size", default="320x256", help="frame size WxH")
    ap.add_argument("--out", default="benchmarks/results/synth_speed.json", help="JSON output path")
    args = ap.parse_args()
    width, height = parse_synth_size(args.size)
    result = {"command": " ".join([Path(sys.executable).name, *sys.argv]), "machine": machine(),
              "size": [width, height], "frames_per_pass": args.frames, "repeats": args.repeats, "render": {}}
    for scene in ("abdomen", "colon"):
        for lighting in ("constant", "endoscope", "severe"):
            cfg = SynthConfig(scene=scene, lighting=lighting, frames=args.frames, width=width, height=height)
            result["render"][f"{scene}/{lighting}"] = r = render_rate(cfg, args.repeats)
            print(f"{scene}/{lighting}: {r['render_frames_per_s_median']:.1f} frames/s rendering, "
                  f"{r['render_cpu_ms_per_frame_median']:.0f} CPU-ms/frame "
                  f"(bare ray cast {r['baseline_open3d_cast_rays_only_frames_per_s_median']:.1f}), "
                  f"set-up {r['setup_s_median']:.2f} s", flush=True)
    result["write"] = write_costs(SynthConfig(width=width, height=height), args.repeats)
    print(f"write: PNG {result['write']['png_ms_per_frame_median']:.1f} ms/frame, "
          f"TIFF {result['write']['tiff_ms_per_frame_median']:.1f} ms/frame")
    times = []
    with tempfile.TemporaryDirectory() as tmp:
        for k in range(args.repeats):
            t0 = time.perf_counter()
            generate(SynthConfig(width=width, height=height), Path(tmp) / f"seq{k}", progress=False)
            times.append(time.perf_counter() - t0)
    result["generate_default_60_frames_s_median"] = statistics.median(times)
    print(f"generate (60 frames, abdomen/endoscope, all files): {statistics.median(times):.2f} s")
    result["machine"]["load_average_at_end"] = list(os.getloadavg())
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
