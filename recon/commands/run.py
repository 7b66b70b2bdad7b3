"""`recon run`: reconstruct a sequence into a mesh, a point cloud, a trajectory and a rerun recording.

The flags are generated from ``pipelines.run_config.RunConfig`` (one declaration per option).
"""

import argparse
from pathlib import Path

HELP = "reconstruct a video or sequence: depth + poses -> TSDF mesh, point cloud, trajectory, rerun recording"
DESCRIPTION = (
    "Predict depth (DepthNet) and camera motion (PoseNet) for every frame, give the depth a scale, fuse "
    "keyframes into a TSDF (Open3D VoxelBlockGrid) and extract a coloured mesh. Input: a video file with "
    "--intrinsics, an image folder with an intrinsics file, or a dataset spec. No ground truth is needed: "
    "the scale comes from GT depth when the sequence has it (the paper's protocol), else from stereo "
    "matching when a right view and a baseline exist, else the output is in relative units (stated in every "
    "output). Writes mesh.ply, points.ply, trajectory.txt (TUM: camera-to-world, metres, seconds), "
    "depth/%06d.png, depth.npz, config.yaml, summary.json and recording.rrd into --out. With no arguments it "
    "reconstructs the synthetic demo sequence (generated on first use) with the shipped demo weights."
)
EPILOG = (
    "examples:\n"
    "  recon run                                              # the synthetic demo\n"
    "  recon run --sequence clip.mp4 --intrinsics K.txt       # your own video, no GT\n"
    "  recon run --sequence scared/d1k1 --weights WEIGHTS/    # SCARED, per-frame GT median scaling\n"
    "  recon run --config outputs/demo/config.yaml --no-recording   # re-run saved settings"
)
FORMATTER = argparse.RawDescriptionHelpFormatter  # the generated help states each default itself


def add_arguments(parser) -> None:
    from pipelines.run_config import GROUP_TITLES, RunConfig
    from recon.cliargs import add_config_arguments

    parser.epilog = EPILOG
    parser.add_argument("--config", default=None, metavar="YAML",
                        help="settings file (a run's config.yaml; relative paths in it are relative to its "
                             "folder); flags given here override it")
    add_config_arguments(parser, RunConfig, GROUP_TITLES)


def build_config(args):
    """RunConfig from ``--config`` (if given) with the typed flags applied."""
    from pipelines.run_config import RunConfig, resolve_config_paths
    from recon.cliargs import config_from_args
    from recon.config import load_config

    base = RunConfig()
    if args.config:  # its relative paths are relative to its folder
        base = resolve_config_paths(load_config(RunConfig, args.config), Path(args.config).parent)
    return config_from_args(RunConfig, args, base)


def run(args) -> int:
    from pipelines.reconstruct import DEMO_SEQUENCE, ensure_demo_sequence, reconstruct

    cfg = build_config(args)
    if cfg.sequence == DEMO_SEQUENCE:
        ensure_demo_sequence(cfg.data_root, cfg.verbose, cfg.progress)
    summary = reconstruct(cfg)
    report(summary)
    return 0


def report(summary) -> None:
    """The run's outcome in a few lines (units and scale mode always stated)."""
    outs, units = summary.outputs, summary.units
    print(f"{summary.frames} frames ({summary.keyframes} fused) in {summary.total_s:.1f} s "
          f"({summary.frames_per_s:.1f} frames/s); depth {summary.depth_source}, poses {summary.pose_source}")
    factor = summary.scale.factor
    print(f"scale:      {summary.scale.mode}" + (f" (factor {factor:.6g})" if factor is not None else "")
          + f"; units: {units.description}")
    fov, view = summary.fov, summary.view
    if fov is not None:
        print(f"mask:       --mask {fov.mode}: {fov.found['shape']} ({fov.found['source']}), "
              f"{100 * fov.masked_share:.1f}% of the frame masked, {100 * fov.masked_share_working:.1f}% of "
              f"the working image; {outs.get('mask.png')}")
    if view is not None:
        b, K = view.box, view.K_working
        print(f"view:       {view.fit} {view.frame_size[0]}x{view.frame_size[1]} box x {b['x0']}+{b['width']}, "
              f"y {b['y0']}+{b['height']} -> {view.size[0]}x{view.size[1]}"
              + (f" ({100 * view.view_kept:.1f}% of the field of view kept)" if view.view_kept is not None else "")
              + f"; K_working fx {K[0][0]:.4g} "
              f"fy {K[1][1]:.4g} cx {K[0][2]:.4g} cy {K[1][2]:.4g}")
    print(f"mesh:       {outs.get('mesh.ply')} ({summary.mesh_stats.vertices} vertices, "
          f"{summary.mesh_stats.faces} faces)")
    print(f"points:     {outs.get('points.ply')}")
    print(f"trajectory: {outs.get('trajectory.txt')}")
    if "recording.rrd" in outs:
        print(f"recording:  {outs['recording.rrd']}  (view with: rerun {outs['recording.rrd']})")
    mesh_eval = summary.evaluation.mesh
    if mesh_eval is not None:
        acc, comp = mesh_eval.surface.accuracy, mesh_eval.surface.completeness
        print(f"mesh vs GT: accuracy {acc:.3f} mm" + (f", completeness {comp:.3f} mm" if comp is not None else ""))
    if summary.adaptation is not None:
        ad = summary.adaptation
        print(f"adaptation: {'reused, ' if ad.cached else ''}{ad.reason}"
              + (f"; weights: {outs['adapted.ckpt']}" if "adapted.ckpt" in outs else ""))
    if summary.quality is not None:
        for line in quality_lines(summary.quality):
            print(line)
    print(f"summary:    {outs.get('summary.json')}")


def quality_lines(q) -> list[str]:
    """The quality block of the summary (``recon.quality.Quality``) as a few lines."""
    def fmt(x, pct=False):
        if x is None or x != x:
            return "n/a"
        return f"{100 * x:.1f} %" if pct else f"{x:.4f}"

    c, h = q.consistency, q.heldout
    doubtful = ", ".join(map(str, q.doubtful_frames[:12])) + (" ..." if len(q.doubtful_frames) > 12 else "")
    return [f"quality:    held-out photometric error {fmt(h.mean) if h is not None else 'n/a'}"
            + (f" ({len(h.frames)} held-out frames)" if h is not None else ""),
            f"            depth consistency: median {fmt(c.median, True)} relative error, "
            f"{fmt(c.share, True)} of co-visible pixels within {100 * c.threshold:.0f} % ({len(c.frames)} keyframes)",
            f"            frames tracked {fmt(q.tracked_share, True)}; view masked {fmt(q.masked_share, True)}; "
            f"doubtful frames: {doubtful or 'none'}"]
