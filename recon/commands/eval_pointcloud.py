"""`recon eval-pointcloud`: Table 9's point-cloud metrics from depth, or mesh-to-mesh distances."""

HELP = "evaluate point clouds from depth + K (Table 9), or a mesh against a GT mesh"
DESCRIPTION = (
    "Depth mode: per frame, the prediction is prepared as in eval-depth (resize, median scaling, clamp), "
    "both depth maps are back-projected with K, and accuracy (pred -> nearest GT point, mm), sq_rel and "
    "rmse_log on per-point ranges |p| of pixel-matched points, completeness (GT -> pred), chamfer (their "
    "mean) and fscore at --tau mm are computed. Mesh mode (--pred and --gt meshes): both surfaces are "
    "sampled (--samples, --seed) and the same distances reported."
)
EPILOG = """\
JSON keys, depth mode (exactly these):
  mode                "depth"
  accuracy, sq_rel, rmse_log, completeness, chamfer, fscore   {"mean", "ci95": [lo, hi]}
  n_frames, n_frames_total, n_frames_excluded
  per_frame           [{"frame", <6 metrics>, "scale", "n_valid", "n_excluded", "n_nonfinite"}]
  warnings            as eval-depth
  settings            the options used, plus "K" (3x3 at the GT resolution)
JSON keys, mesh mode (exactly these):
  mode ("mesh"), accuracy, completeness, chamfer, fscore, precision, recall (floats, mm / fractions),
  n_pred_points, n_gt_points, settings
K: --intrinsics (.txt 3x3/4x4, .json {"K"} or fx/fy/cx/cy [+width/height], OpenCV .yaml M1), else the
sequence's K, else the SCARED normalised K (fx=0.82W, fy=1.02H, centre) at the GT resolution."""


def add_arguments(parser) -> None:
    import argparse

    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.epilog = EPILOG
    parser.add_argument("--pred", required=True, help="predicted depth (as eval-depth) or a mesh (.ply/.obj)")
    parser.add_argument("--gt", required=True, help="GT depth (as eval-depth) or a GT mesh (.ply/.obj)")
    parser.add_argument("--tau", type=float, default=1.0, help="F-score distance threshold in mm (default 1.0)")
    parser.add_argument("--min-depth", type=float, default=1e-3, help="GT valid above this (mm) (default 1e-3)")
    parser.add_argument("--max-depth", type=float, default=150.0, help="GT valid below this (mm) (default 150)")
    parser.add_argument("--no-median-scaling", action="store_true", help="use absolute predicted depths")
    parser.add_argument("--disp", action="store_true", help="prediction is sigmoid disparity")
    parser.add_argument("--intrinsics", metavar="FILE", help="K at the GT resolution (default: sequence K, else SCARED normalised K)")
    parser.add_argument("--stride", type=int, default=1,
                        help="depth mode: keep every STRIDE-th pixel of both clouds (K adjusted); 2-4 speeds up full-resolution "
                             "SCARED frames 4-16x; accuracy is biased up by the sparser GT cloud (about the GT pixel spacing) (default 1)")
    parser.add_argument("--samples", type=int, default=200000, help="mesh mode: surface samples per mesh (default 200000)")
    parser.add_argument("--seed", type=int, default=0, help="mesh mode: sampling seed (default 0)")
    parser.add_argument("--crop-to-pred-bbox", action="store_true", help="mesh mode: ignore GT outside the prediction's bounding box")
    parser.add_argument("--data-root", help="data root for sequence specs (default $RECON_DATA, else ./data)")
    parser.add_argument("--json", metavar="OUT", help="write all results to this JSON file (atomically)")


def run(args) -> int:
    from pipelines.evaluate import PointCloudEvalConfig, evaluate_pointcloud, markdown_table
    from recon.io import write_json_atomic
    from recon.metrics import CLOUD_METRICS, POINTCLOUD_METRICS

    cfg = PointCloudEvalConfig(pred=args.pred, gt=args.gt, tau=args.tau, min_depth=args.min_depth,
                               max_depth=args.max_depth, median_scaling=not args.no_median_scaling, disp=args.disp,
                               intrinsics=args.intrinsics, samples=args.samples, seed=args.seed,
                               crop_to_pred_bbox=args.crop_to_pred_bbox, stride=args.stride, data_root=args.data_root)
    r = evaluate_pointcloud(cfg)
    if args.json:
        write_json_atomic(args.json, r)
    if r["mode"] == "mesh":
        print("### mesh\n\n| metric | value |\n|---|---|")
        for k in CLOUD_METRICS:
            print(f"| {k} | {r[k]:.4f} |")
    else:
        print(markdown_table(r, POINTCLOUD_METRICS, f"point cloud: {r['n_frames']}/{r['n_frames_total']} frames"))
        if r["warnings"]:
            print(f"\n{len(r['warnings'])} warning(s); first: {r['warnings'][0]['message']}")
    return 0
