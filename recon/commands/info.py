"""`recon info`: open a sequence and print its summary (layout, frames, K, ground truth)."""

HELP = "print the summary of a sequence (layout, frames, intrinsics, ground truth)"
DESCRIPTION = (
    "Open a sequence (scared/d1k1, hamlyn/NAME, synthetic/NAME or a folder path; layouts in "
    "data/README.md) and print its summary. With --check every frame, GT depth map and pose is "
    "read and validated, which finds corrupt, truncated or odd-sized frames anywhere in the sequence."
)


def add_arguments(parser) -> None:
    parser.add_argument("--sequence", "-s", required=True,
                        help="sequence spec (scared/d1k1, hamlyn/NAME, synthetic/NAME) or folder path")
    parser.add_argument("--data-root", default=None,
                        help="data root that specs are looked up in; None means $RECON_DATA, else ./data")
    parser.add_argument("--json", action="store_true", help="print the summary as JSON instead of a table")
    parser.add_argument("--check", action="store_true",
                        help="read and validate every frame (and GT depth/pose) instead of only the first")


def check_sequence(seq, progress: bool = True) -> dict:
    """Read every frame of ``seq`` (raising ReconError on the first bad one); returns counts."""
    from tqdm import tqdm

    valid = 0
    for i in tqdm(range(len(seq)), desc=f"checking {seq.name}", disable=not progress, unit="frame"):
        f = seq.frame(i)
        if f.depth is not None:
            valid += int(f.depth_valid.sum())
    return {"frames_read": len(seq), "gt_valid_pixels": valid}


def run(args) -> int:
    import json
    import sys

    from recon.data import open_sequence

    seq = open_sequence(args.sequence, args.data_root)
    summary = seq.summary()
    if args.check:
        summary["check"] = check_sequence(seq, progress=sys.stderr.isatty())
    if args.json:
        print(json.dumps(summary, indent=2))
        return 0
    rows = []
    for key, value in summary.items():
        if isinstance(value, dict):
            value = ", ".join(f"{k}={v:.6g}" if isinstance(v, float) else f"{k}={v}" for k, v in value.items())
        rows.append((key, value))
    width = max(len(k) for k, _ in rows)
    for k, v in rows:
        print(f"{k:<{width}}  {v}")
    return 0
