"""Sequential read speed and memory of the SCARED loaders: download layout (read in place) vs extracted.

Generates the same synthetic sequence in both layouts (``recon.synth``), reads every frame with GT
depth and pose front to back, and writes JSON with frames/s (median of repeats) and the peak of
Python allocations during a pass (tracemalloc), for the extracted layout (the baseline) and the
download layout, measured in the same run.

    python benchmarks/data_read.py [--frames 60] [--size 320x256] [--repeats 3] [--out benchmarks/results/data_read.json]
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
import tracemalloc
from pathlib import Path


def read_all(seq) -> None:
    for i in range(len(seq)):
        seq.frame(i)


def measure(open_fn, repeats: int) -> dict:
    times = []
    for _ in range(repeats):
        seq = open_fn()
        t0 = time.perf_counter()
        read_all(seq)
        times.append(time.perf_counter() - t0)
    seq = open_fn()
    tracemalloc.start()
    read_all(seq)
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    n = len(seq)
    return {"frames": n, "seconds_median": statistics.median(times), "frames_per_s": n / statistics.median(times),
            "peak_python_alloc_mb": peak / 2**20}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=60, help="frames per generated sequence")
    ap.add_argument("--size", default="320x256", help="frame size WxH")
    ap.add_argument("--repeats", type=int, default=3, help="timed passes per layout (median reported)")
    ap.add_argument("--out", default="benchmarks/results/data_read.json", help="JSON result file")
    args = ap.parse_args()

    from recon.data.scared import ScaredDownloadSequence, ScaredSequence
    from recon.io import write_json_atomic
    from recon.synth import SynthConfig, generate

    from recon.config import parse_size

    w, h = parse_size(args.size)
    with tempfile.TemporaryDirectory() as tmp:
        ex = generate(SynthConfig(width=w, height=h, frames=args.frames), Path(tmp) / "ex", progress=False)
        dl = generate(SynthConfig(width=w, height=h, frames=args.frames, layout="scared-download"),
                      Path(tmp) / "dl", progress=False)
        result = {
            "command": " ".join([Path(sys.executable).name, *sys.argv]),
            "machine": {"platform": platform.platform(), "python": platform.python_version(),
                        "cpus": os.cpu_count()},
            "size": [w, h],
            "baseline_extracted": measure(lambda: ScaredSequence(ex), args.repeats),
            "download_in_place": measure(lambda: ScaredDownloadSequence(dl), args.repeats),
        }
    write_json_atomic(args.out, result)
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
