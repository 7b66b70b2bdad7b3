"""`recon export-gt`: a sequence's GT depth (and poses) in the reference's .npz layout, and as TUM."""

HELP = "export GT depth (and relative GT poses + a TUM trajectory) in the reference's .npz layout"
DESCRIPTION = (
    "Writes --out (.npz) with key 'data' = GT depth (N, H, W) float32 mm at the native resolution, 0 where "
    "unknown (the reference's gt_depths.npz). With --poses also writes <out stem>_poses.npz with key "
    "'data' = relative GT poses (N-1, 4, 4): entry i-1 = pose_i . pose_{i-1}^-1 = inv(T_i) @ T_{i-1} for "
    "camera-to-world T, which maps camera i-1 points into camera i (the reference's gt_poses npz; same "
    "direction as `recon predict`'s poses.npy; evaluate with `recon eval-pose --gt-relative`), and "
    "<out stem>_trajectory.txt, the camera-to-world GT poses as TUM in metres with frame i at i/--fps "
    "seconds (for evo: `evo_ape tum <stem>_trajectory.txt outputs/<run>/trajectory.txt -as`)."
)


def add_arguments(parser) -> None:
    from recon.trajectory import NOMINAL_FPS

    parser.add_argument("--sequence", required=True, help="sequence spec (scared/d1k1, synthetic/NAME) or folder")
    parser.add_argument("--out", required=True, help="output .npz for the GT depths")
    parser.add_argument("--poses", action="store_true",
                        help="also write relative GT poses to <out stem>_poses.npz and a TUM trajectory to <out stem>_trajectory.txt")
    parser.add_argument("--fps", type=float, default=NOMINAL_FPS, help=f"frame rate of the TUM timestamps (default {NOMINAL_FPS:g})")
    parser.add_argument("--data-root", help="data root for sequence specs (default $RECON_DATA, else ./data)")


def run(args) -> int:
    from pipelines.evaluate import export_gt

    r = export_gt(args.sequence, args.out, poses=args.poses, fps=args.fps, data_root=args.data_root)
    print(f"wrote {r['depth']} ({r['frames']} frames, {r['size'][0]}x{r['size'][1]})"
          + (f", {r['poses']} and {r['trajectory']}" if r["poses"] else ""))
    return 0
