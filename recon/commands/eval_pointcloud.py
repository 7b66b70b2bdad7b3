"""`recon eval-pointcloud`: Table 9's point-cloud metrics from depth, or mesh / cloud surface distances."""

HELP = "evaluate point clouds from depth + K (Table 9), or a mesh / point cloud against a GT mesh / cloud"
DESCRIPTION = (
    "Depth mode: per frame, the prediction is prepared as in eval-depth (resize, median scaling, clamp), "
    "both depth maps are back-projected with K, and accuracy (pred -> nearest GT point, mm), sq_rel and "
    "rmse_log on per-point ranges |p| of pixel-matched points, completeness (GT -> pred), chamfer (their "
    "mean) and fscore at --tau mm are computed; a `recon run` folder's depth.npz pairs keyframe-only runs "
    "with their GT frames. Surface mode (--pred and --gt are .ply/.obj/... files): meshes are sampled "
    "area-uniformly (--samples; pred with --seed, GT with --seed + 1), files without faces (e.g. SCARED's "
    "point_cloud.obj) are point clouds used as they are (cloud-to-cloud). Crop rule: the GT keeps what lies "
    "inside the prediction's axis-aligned bounding box grown by --crop-margin mm (a mesh: the triangles "
    "whose centroid is inside, sampled afterwards; a cloud: its points inside); --no-crop uses all of it. "
    "`recon run`'s summary.json uses the same function and defaults."
)
EPILOG = """\
JSON keys, depth mode (exactly these):
  mode                "depth"
  accuracy, sq_rel, rmse_log, completeness, chamfer, fscore   {"mean", "ci95": [lo, hi]}
  n_frames, n_frames_total, n_frames_excluded
  per_frame           [{"frame", <6 metrics>, "scale", "n_valid", "n_excluded", "n_nonfinite"}]
  warnings            as eval-depth
  protocol            as eval-depth
  units               {metric: unit}: accuracy / sq_rel / completeness / chamfer / tau "mm", rmse_log
                      "log ratio", fscore "fraction", ...
  settings            the options used, plus "K" (3x3 at the GT resolution)
JSON keys, surface mode (exactly these):
  mode ("mesh"), accuracy, completeness, chamfer, precision, recall, fscore (mm / fractions), tau,
  n_pred_points, n_gt_points, pred_kind, gt_kind ("mesh" | "cloud"), crop_margin, n_samples, seed,
  units ({metric: unit}: "mm" or "fraction"), settings
K: --intrinsics (.txt 3x3/4x4, .json {"K"} or fx/fy/cx/cy [+width/height], OpenCV .yaml M1), else the
sequence's K, else the SCARED normalised K (fx=0.82W, fy=1.02H, centre) at the GT resolution.
Exit status 2 on unusable input (unreadable or empty clouds, no GT inside the crop, ...)."""


def add_arguments(parser) -> None:
    import argparse

    from pipelines.evaluate import PointCloudEvalConfig
    from recon.cliargs import add_config_arguments
    from recon.commands.eval_depth import add_pred_kind_arguments
    from recon.evaluation import DEFAULT_CROP_MARGIN_MM

    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.epilog = EPILOG
    add_config_arguments(parser, PointCloudEvalConfig)
    add_pred_kind_arguments(parser)
    crop = parser.add_mutually_exclusive_group()  # crop_margin: a length, or None (--no-crop)
    crop.add_argument("--crop-margin", type=float, default=DEFAULT_CROP_MARGIN_MM, metavar="MM",
                      help=f"surface mode: crop the GT to the prediction's bounding box grown by MM (default "
                           f"{DEFAULT_CROP_MARGIN_MM:g})")
    crop.add_argument("--no-crop", action="store_true", help="surface mode: use all of the GT")
    parser.add_argument("--json", metavar="OUT", help="write all results to this JSON file (atomically)")


def run(args) -> int:
    import dataclasses

    from pipelines.evaluate import PointCloudEvalConfig, evaluate_pointcloud, markdown_table
    from recon.cliargs import config_from_args
    from recon.commands.eval_depth import pred_kind
    from recon.io import write_json_atomic
    from recon.metrics import CLOUD_METRICS, POINTCLOUD_METRICS
    from recon.validate import writable_file

    if args.json:  # checked before the evaluation runs: nothing is computed for an unwritable file
        writable_file("--json", args.json)
    cfg = dataclasses.replace(config_from_args(PointCloudEvalConfig, args), pred_kind=pred_kind(args),
                              crop_margin=None if args.no_crop else args.crop_margin)
    r = evaluate_pointcloud(cfg)
    if args.json:
        write_json_atomic(args.json, r)
    if r["mode"] == "mesh":
        print(f"### surface: {r['pred_kind']} ({r['n_pred_points']} points) vs GT {r['gt_kind']} "
              f"({r['n_gt_points']} points)\n\n| metric | unit | value |\n|---|---|---|")
        for k in CLOUD_METRICS:
            print(f"| {k} | {r['units'][k]} | {r[k]:.4f} |")
    else:
        print(markdown_table(r, POINTCLOUD_METRICS, f"point cloud: {r['n_frames']}/{r['n_frames_total']} frames"))
        if r["warnings"]:
            print(f"\n{len(r['warnings'])} warning(s); first: {r['warnings'][0]['message']}")
    return 0
