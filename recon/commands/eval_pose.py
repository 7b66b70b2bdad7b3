"""`recon eval-pose`: the reference's snippet ATE / RE, evo's Sim(3) ATE, RPE and a trajectory plot."""

HELP = "evaluate a predicted trajectory (reference snippet ATE/RE, Sim(3) ATE as evo, RPE; optional plot)"
DESCRIPTION = (
    "Protocol. ate_snippet / re_snippet: the reference's evaluate_pose.py. With the N relative motions "
    "inv(T_{i+1}) T_i of each trajectory (camera i -> camera i+1), for i in range(0, N - 1) the window is "
    "motions[i : i + snippet - 1] (the tail windows are shorter), chained from the identity by right "
    "multiplication as the reference does; the prediction's positions get the least-squares scale "
    "s = sum(g.p)/sum(|p|^2); ate = sqrt(sum |s p - g|^2) / k over the window's k positions; re = sum of "
    "the rotation angles of the k chained rotations / k (radians); both are averaged over the windows "
    "(std: np.std, as the reference prints). ate_sim3: RMSE of the positions after Umeyama Sim(3) "
    "alignment of the whole trajectory in mm; ate_sim3_m, the same in m, = `evo_ape tum gt.txt est.txt -as` "
    "(recon's TUM files are in m). ate_window_rmse: a different variant (full windows only, RMSE over positions "
    "relative to each window's first camera). RPE: frame-to-frame errors after the Sim(3) scale, RMSE."
)
EPILOG = """\
JSON keys (exactly these; lengths in mm, the GT's unit; "units" names each metric's unit):
  ate_sim3, sim3_scale                    floats (ate_sim3 in mm)
  ate_sim3_m                              ate_sim3 in metres: what `evo_ape tum gt.txt est.txt -as` prints
  ate_snippet, ate_snippet_std, ate_snippet_ci95    the reference's snippet ATE (mean, np.std, [lo, hi])
  re_snippet, re_snippet_std, re_snippet_ci95       the reference's snippet RE, radians
  ate_window_rmse                         RMSE variant over full windows (null if too few poses)
  rpe_trans, rpe_rot                      RMSE of frame-to-frame errors (mm, degrees)
  n_poses, n_snippets, track_length
  per_snippet         [{"start", "n_positions", "ate", "re", "scale"}]
  units               {metric: unit}: "mm", "m", "rad", "deg", "ratio" (per_snippet's ate / re / scale too)
  association         {"method": "timestamps" | "index", "t_max_diff", "n_pred", "n_gt", "n_matched"}
  plot                the PNG path or null
  settings            the options used
Inputs: TUM files (timestamp tx ty tz qx qy qz qw; metres, seconds), KITTI files (12 values, metres),
.npy/.npz (key data/poses/arr_0) arrays (N,4,4) camera-to-world in mm, relative motions (N-1,4,4)
(entry i maps camera i into camera i+1) with --relative (pred) / --gt-relative (GT), `recon run`
folders (trajectory.txt), `recon predict` folders (poses.npy, relative), or a sequence with GT poses
(frame i at i/--fps s). Two timestamped files are associated by timestamp like evo (--t-max-diff);
otherwise lengths must match (a sequence's frame clock is used when they differ).
Exit status 2 on unusable input (unknown format, lengths that cannot be paired, NaN poses)."""


def add_arguments(parser) -> None:
    import argparse

    from pipelines.evaluate import PoseEvalConfig
    from recon.cliargs import add_config_arguments

    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.epilog = EPILOG
    add_config_arguments(parser, PoseEvalConfig)
    parser.add_argument("--json", metavar="OUT", help="write all results to this JSON file (atomically)")


def run(args) -> int:
    from pipelines.evaluate import PoseEvalConfig, evaluate_pose
    from recon.cliargs import config_from_args
    from recon.io import write_json_atomic
    from recon.validate import writable_file

    if args.json:  # checked before the evaluation runs: nothing is computed for an unwritable file
        writable_file("--json", args.json)
    cfg = config_from_args(PoseEvalConfig, args)
    r = evaluate_pose(cfg)
    if args.json:
        write_json_atomic(args.json, r)
    a = r["association"]
    how = (f"associated by timestamp ({a['n_matched']} of {a['n_pred']} predicted poses)" if a["method"] == "timestamps"
           else "paired by index")
    print(f"### pose: {r['n_poses']} poses {how}, {r['n_snippets']} snippets (track length {r['track_length']})\n")
    units = r["units"]
    print("| metric | unit | value | 95% CI |\n|---|---|---|---|")
    for k in ("ate_snippet", "re_snippet"):
        lo, hi = r[f"{k}_ci95"]
        print(f"| {k} | {units[k]} | {r[k]:.4f} ± {r[k + '_std']:.4f} | [{lo:.4f}, {hi:.4f}] |")
    for k in ("ate_sim3", "ate_sim3_m", "sim3_scale", "ate_window_rmse", "rpe_trans", "rpe_rot"):
        if r[k] is not None:
            print(f"| {k} | {units[k]} | {r[k]:.6f} | |" if k == "ate_sim3_m" else f"| {k} | {units[k]} | {r[k]:.4f} | |")
    print("\n(lengths in mm, the GT's unit: TUM / KITTI metres are read as mm; ate_sim3_m is what "
          "`evo_ape tum GT PRED -as` prints for TUM files)")
    return 0
