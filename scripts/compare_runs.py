"""Are two `recon run` output folders the same result? Exit 0 when they are, 1 with the differences.

    .venv/bin/python scripts/compare_runs.py outputs/demo /tmp/demo_before/demo

Every file is compared byte for byte, except two that carry the time of the run:
``summary.json`` is compared without its timing fields (``timings_s``, ``total_s``,
``frames_per_s``) and its date and commit (``provenance.date``, ``provenance.git_commit``), and
``recording.rrd`` by content: per entity, its rows in frame order with every component's values,
without rerun's row ids, log times and the recording's start time (how rerun splits rows into
chunks depends on timing too). Used to show that a refactor left the demo's outputs unchanged.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

VOLATILE_SUMMARY = ("timings_s", "total_s", "frames_per_s")
VOLATILE_PROVENANCE = ("date", "git_commit", "git_dirty")
VOLATILE_COLUMNS = ("rerun.controls.RowId", "log_time", "RecordingInfo:start_time")


def summary_content(path: Path) -> dict:
    data = json.loads(path.read_text())
    for key in VOLATILE_SUMMARY:
        data.pop(key, None)
    for key in VOLATILE_PROVENANCE:
        data.get("provenance", {}).pop(key, None)
    return data


def recording_content(path: Path) -> dict[str, list]:
    """entity path -> sorted rows of (frame, column, value) without the volatile columns."""
    import rerun.chunk as rc

    rows: dict[str, list] = {}
    for chunk in rc.RrdReader(str(path)).store().stream():
        batch = chunk.to_record_batch()
        entity = batch.schema.metadata[b"rerun:entity_path"].decode()
        columns = {n: batch.column(n).to_pylist() for n in batch.schema.names if n not in VOLATILE_COLUMNS}
        frames = columns.pop("frame", [None] * batch.num_rows)
        for i, frame in enumerate(frames):
            rows.setdefault(entity, []).append((-1 if frame is None else frame,
                                                json.dumps({k: v[i] for k, v in sorted(columns.items())},
                                                           sort_keys=True, default=str)))
    return {e: sorted(r) for e, r in sorted(rows.items())}


def differences(a: Path, b: Path) -> list[str]:
    names_a = {p.relative_to(a).as_posix() for p in a.rglob("*") if p.is_file()}
    names_b = {p.relative_to(b).as_posix() for p in b.rglob("*") if p.is_file()}
    out = [f"only in {a.name}: {n}" for n in sorted(names_a - names_b)]
    out += [f"only in {b.name}: {n}" for n in sorted(names_b - names_a)]
    for name in sorted(names_a & names_b):
        pa, pb = a / name, b / name
        if name == "summary.json":
            same = summary_content(pa) == summary_content(pb)
        elif name.endswith(".rrd"):
            ra, rb = recording_content(pa), recording_content(pb)
            same = ra == rb
            if not same:
                out += [f"{name}: entity {e} differs" for e in sorted(set(ra) | set(rb)) if ra.get(e) != rb.get(e)][:10]
                continue
        else:
            same = pa.read_bytes() == pb.read_bytes()
        if not same:
            out.append(f"{name}: differs")
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("a", type=Path)
    ap.add_argument("b", type=Path)
    args = ap.parse_args(argv)
    diff = differences(args.a, args.b)
    for line in diff:
        print(line)
    print("same result" if not diff else f"{len(diff)} difference(s)")
    return 1 if diff else 0


if __name__ == "__main__":
    sys.exit(main())
