"""`recon export-gt`: GT depth (and poses) of a sequence or of a split file's lines, in the reference's .npz layout."""

import sys

HELP = "export GT depth (and relative GT poses + a TUM trajectory) in the reference's .npz layout, or GT poses as TUM"
DESCRIPTION = (
    "Writes --out (.npz) with key 'data' = GT depth (N, H, W) float32 mm at the native resolution, 0 where "
    "unknown (the reference's gt_depths.npz): every frame of --sequence, or one entry per line of --split "
    "(the reference's 'dataset3/keyframe4 390 l' lines, relative to <data root>/scared), in the file's order. "
    "With --poses also writes <out stem>_poses.npz with key 'data' = relative GT poses (M, 4, 4), each "
    "inv(T_b) @ T_a for camera-to-world poses of frames a -> b = a + 1, which maps camera-a points into "
    "camera b (the reference's gt_poses npz; same direction as `recon predict`'s poses.npy; evaluate with "
    "`recon eval-pose --gt-relative`), key 'frames' (M, 2) = the frame numbers (a, b) and, for --split, key "
    "'lines' (M, 2) = their line numbers. Frames pair by number: a motion across a missing frame, or between "
    "split lines that are not consecutive frames of one keyframe, is skipped and reported. --sequence --poses "
    "also writes <out stem>_trajectory.txt, the camera-to-world GT poses as TUM in metres, frame f at "
    "(f - first frame) / --fps seconds (for evo: `evo_ape tum <stem>_trajectory.txt "
    "outputs/<run>/trajectory.txt -as`). --out chosen by its extension: .npz as above; .txt writes only the "
    "sequence's GT trajectory as TUM (metres, seconds, the same file); any other extension is an error. A "
    "split line naming a missing folder or frame is an error naming the line (exit status 2)."
)


def add_arguments(parser) -> None:
    import argparse

    from recon.commands.info import add_progress_argument
    from recon.trajectory import NOMINAL_FPS

    which = parser.add_mutually_exclusive_group(required=True)
    which.add_argument("--sequence", help="sequence spec (scared/d1k1, synthetic/NAME) or folder")
    which.add_argument("--split", help="split file (lines 'dataset3/keyframe4 390 l'): export exactly its lines, in order")
    parser.add_argument("--out", required=True, help="output file: .npz = GT depths in the reference's layout, "
                                                     ".txt = the GT trajectory as TUM (metres, seconds)")
    parser.add_argument("--poses", action="store_true",
                        help="also write relative GT poses to <out stem>_poses.npz (and, for --sequence, a TUM "
                             "trajectory to <out stem>_trajectory.txt)")
    parser.add_argument("--fps", type=float, default=None,
                        help=f"frame rate of the TUM timestamps (default: the sequence's own: a video's, a synthetic "
                             f"tree's, else {NOMINAL_FPS:g}; the clock recon run uses)")
    parser.add_argument("--data-root", help="data root for sequence specs and split folders (default $RECON_DATA, else ./data)")
    add_progress_argument(parser)
    parser.add_argument("--no-undistort", dest="undistort", action="store_false", default=argparse.SUPPRESS,
                        help="GT of a sequence as stored (the reference's protocol); default: undistorted when the "
                             "calibration has distortion coefficients, as recon predict / run undistort their frames")


def run(args) -> int:
    from pipelines.evaluate import export_gt
    from recon.commands.info import show_progress

    r = export_gt(args.sequence, args.out, poses=args.poses, fps=args.fps, data_root=args.data_root,
                  split=args.split, undistort=getattr(args, "undistort", True), progress=show_progress(args))
    for notice in r["notices"]:
        print(f"NOTICE: {notice}", file=sys.stderr)
    what = f"{r['lines']} split lines" if r["lines"] is not None else f"{r['frames']} frames"
    if r["depth"] is None:
        print(f"wrote {r['trajectory']} ({what}, TUM: camera-to-world, metres, seconds)")
        return 0
    wrote = [p for p in (r["poses"], r["trajectory"]) if p]
    print(f"wrote {r['depth']} ({what}, {r['size'][0]}x{r['size'][1]})"
          + (f", {' and '.join(wrote)} ({r['motions']} motions)" if wrote else ""))
    return 0
