"""`recon eval-pose`: 5-frame snippet ATE (SfMLearner), Sim(3) ATE, RPE and a trajectory plot."""

HELP = "evaluate a predicted trajectory (snippet ATE, Sim(3) ATE, RPE; optional plot)"
DESCRIPTION = (
    "Snippet ATE (SfMLearner protocol): every overlapping k-frame window is expressed relative to its "
    "first camera, the prediction gets the least-squares scale, ATE = RMSE of the k positions; "
    "re_snippet = mean rotation error (degrees) of frames 1..k-1 of the window. ate_sim3: RMSE after "
    "Umeyama Sim(3) alignment of the whole trajectory; RPE: frame-to-frame errors after that scale."
)
EPILOG = """\
JSON keys (exactly these):
  ate_snippet, ate_snippet_sfmlearner, re_snippet   {"mean", "std", "ci95": [lo, hi]} over snippets
                      (ate_snippet_sfmlearner = sqrt(sum |e|^2)/k, the normalisation of SfMLearner's
                      and the reference's code, = ate_snippet/sqrt(k))
  ate_sim3, sim3_scale, rpe_trans, rpe_rot           floats (GT units; rpe_rot degrees, RMSE)
  n_frames, n_snippets
  per_snippet         [{"start", "ate", "ate_sfmlearner", "re", "scale"}]
  plot                the PNG path or null
  settings            the options used
Inputs: TUM files, .npy/.npz (key data) arrays (N,4,4) camera-to-world, relative motions (N-1,4,4)
(entry i maps camera i into camera i+1) with --relative (pred) / --gt-relative (GT), `recon run`
folders (trajectory.txt), `recon predict` folders (poses.npy, relative), or a sequence with GT poses."""


def add_arguments(parser) -> None:
    import argparse

    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.epilog = EPILOG
    parser.add_argument("--pred", required=True, help="predicted trajectory (TUM, .npy, run/predict folder)")
    parser.add_argument("--gt", required=True, help="GT trajectory (TUM, .npy/.npz, or sequence spec with GT poses)")
    parser.add_argument("--snippet", type=int, default=5, help="snippet length for the SfMLearner ATE (default 5)")
    parser.add_argument("--relative", action="store_true", help="--pred array holds relative motions (recon predict's poses.npy)")
    parser.add_argument("--gt-relative", action="store_true", help="--gt array holds relative motions (reference / export-gt pose exports)")
    parser.add_argument("--plot", metavar="OUT.png", help="draw the Sim(3)-aligned trajectories (top and side views)")
    parser.add_argument("--data-root", help="data root for sequence specs (default $RECON_DATA, else ./data)")
    parser.add_argument("--json", metavar="OUT", help="write all results to this JSON file (atomically)")


def run(args) -> int:
    from pipelines.evaluate import PoseEvalConfig, evaluate_pose
    from recon.io import write_json_atomic

    cfg = PoseEvalConfig(pred=args.pred, gt=args.gt, snippet=args.snippet, relative=args.relative,
                         gt_relative=args.gt_relative, plot=args.plot, data_root=args.data_root)
    r = evaluate_pose(cfg)
    if args.json:
        write_json_atomic(args.json, r)
    print(f"### pose: {r['n_frames']} frames, {r['n_snippets']} snippets of {cfg.snippet}\n")
    print("| metric | value | 95% CI |\n|---|---|---|")
    for k in ("ate_snippet", "ate_snippet_sfmlearner", "re_snippet"):
        v = r[k]
        print(f"| {k} | {v['mean']:.4f} ± {v['std']:.4f} | [{v['ci95'][0]:.4f}, {v['ci95'][1]:.4f}] |")
    for k in ("ate_sim3", "sim3_scale", "rpe_trans", "rpe_rot"):
        print(f"| {k} | {r[k]:.4f} | |")
    return 0
