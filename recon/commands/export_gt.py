"""`recon export-gt`: a sequence's GT depth (and relative poses) in the reference's .npz layout."""

HELP = "export GT depth (and relative GT poses) in the reference's .npz layout"
DESCRIPTION = (
    "Writes --out (.npz) with key 'data' = GT depth (N, H, W) float32 mm at the native resolution, 0 where "
    "unknown (the reference's gt_depths.npz). With --poses also writes <out stem>_poses.npz with key "
    "'data' = relative GT poses (N-1, 4, 4): entry i-1 = pose_i . pose_{i-1}^-1 = inv(T_i) @ T_{i-1} for "
    "camera-to-world T, which maps camera i-1 points into camera i (the reference's gt_poses npz; same "
    "direction as `recon predict`'s poses.npy; evaluate with `recon eval-pose --gt-relative`)."
)


def add_arguments(parser) -> None:
    parser.add_argument("--sequence", required=True, help="sequence spec (scared/d1k1, synthetic/NAME) or folder")
    parser.add_argument("--out", required=True, help="output .npz for the GT depths")
    parser.add_argument("--poses", action="store_true", help="also write relative GT poses to <out stem>_poses.npz")
    parser.add_argument("--data-root", help="data root for sequence specs (default $RECON_DATA, else ./data)")


def run(args) -> int:
    from pipelines.evaluate import export_gt

    r = export_gt(args.sequence, args.out, poses=args.poses, data_root=args.data_root)
    print(f"wrote {r['depth']} ({r['frames']} frames, {r['size'][0]}x{r['size'][1]})"
          + (f" and {r['poses']}" if r["poses"] else ""))
    return 0
