"""`recon run`: reconstruct a sequence into a mesh, a point cloud, a trajectory and a rerun recording."""

HELP = "reconstruct a sequence: depth + poses -> TSDF mesh, point cloud, trajectory, rerun recording"
DESCRIPTION = (
    "Predict depth (DepthNet) and camera motion (PoseNet) for every frame, scale the depth to mm "
    "(per-frame median scaling against GT depth when the sequence has it), fuse keyframes into a TSDF "
    "(Open3D VoxelBlockGrid) and extract a coloured mesh. Writes mesh.ply, points.ply, trajectory.txt "
    "(TUM, camera-to-world, mm), depth/%%06d.png (uint16, 0.01 mm units), depth.npz (mm), summary.json "
    "and recording.rrd into --out. With no arguments it reconstructs the synthetic demo sequence "
    "(generated on first use) with the shipped demo weights."
)


def _size(text: str):
    import argparse

    from recon.config import parse_size
    from recon.errors import ReconError

    try:
        return parse_size(text)
    except ReconError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def add_arguments(parser) -> None:
    parser.add_argument("--sequence", default="synthetic/demo",
                        help="sequence spec (scared/d1k1, hamlyn/NAME, synthetic/NAME) or a folder")
    parser.add_argument("--data-root", default=None, help="data root (default: $RECON_DATA, else ./data)")
    parser.add_argument("--weights", default=None,
                        help="recon checkpoint or reference weights folder (default: the shipped demo "
                             "weights recon/assets/demo.ckpt; oracle GT depth+poses while they are missing)")
    parser.add_argument("--out", default=None, help="output folder (default: outputs/<sequence name>)")
    parser.add_argument("--device", choices=["auto", "cpu", "cuda"], default="auto",
                        help="device for the networks and the TSDF")
    parser.add_argument("--precision", choices=["auto", "fp32", "bf16", "fp16"], default="auto",
                        help="network inference precision (auto: bf16 where fast)")
    parser.add_argument("--depth-source", choices=["net", "gt"], default="net",
                        help="depth from DepthNet or the sequence's GT (oracle, to check the geometry)")
    parser.add_argument("--pose-source", choices=["net", "gt"], default="net",
                        help="poses from PoseNet or the sequence's GT (oracle)")
    parser.add_argument("--no-gt-scale", dest="gt_scale", action="store_false",
                        help="do not median-scale each frame against GT depth; use one global scale")
    parser.add_argument("--scale", type=float, default=None,
                        help="one global scale for network depth and translations (network units -> mm)")
    parser.add_argument("--max-depth", type=float, default=150.0, help="depth cap in mm for back-projection/fusion")
    parser.add_argument("--stride", type=int, default=1, help="fuse and record every N-th frame (keyframes)")
    parser.add_argument("--depth-on-keyframes-only", action="store_true",
                        help="fast path: run DepthNet on keyframes only (depth outputs hold keyframes only)")
    parser.add_argument("--voxel-size", type=float, default=None,
                        help="TSDF voxel size in mm (default: clamp(median depth / 80, 0.25, 4))")
    parser.add_argument("--truncation", type=float, default=None, help="TSDF truncation in mm (default: 5 voxels)")
    parser.add_argument("--block-count", type=int, default=20000,
                        help="TSDF voxel budget in blocks of 16^3 voxels (~80 kB each)")
    parser.add_argument("--min-weight", type=float, default=None,
                        help="marching-cubes weight threshold (default: min(3, keyframes))")
    parser.add_argument("--batch-size", type=int, default=8, help="frames per network batch")
    parser.add_argument("--size", type=_size, default=None,
                        help="working resolution WxH (default: the network's input size, or native in oracle mode)")
    parser.add_argument("--frames", type=int, default=None, help="use only the first N frames")
    parser.add_argument("--no-recording", dest="recording", action="store_false", help="do not write recording.rrd")
    parser.add_argument("--spawn", action="store_true", help="also stream the recording to a spawned rerun viewer")
    parser.add_argument("--no-appearance", dest="appearance", action="store_false",
                        help="do not log AFNet/OFNet outputs to the recording")
    parser.add_argument("--appearance-every", type=int, default=10,
                        help="log AFNet/OFNet outputs (appearance flow, optical flow, visibility, refined frame) "
                             "on every N-th keyframe; each costs three extra network passes")
    parser.add_argument("--no-eval", dest="evaluate", action="store_false",
                        help="skip the metrics against GT")
    parser.add_argument("--no-progress", dest="progress", action="store_false", help="no progress bar")


def run(args) -> int:
    from pipelines.reconstruct import RunConfig, reconstruct

    cfg = RunConfig(
        sequence=args.sequence, data_root=args.data_root, weights=args.weights, out=args.out, device=args.device,
        precision=args.precision, depth_source=args.depth_source, pose_source=args.pose_source,
        gt_scale=args.gt_scale, scale=args.scale, max_depth=args.max_depth, stride=args.stride,
        depth_on_keyframes_only=args.depth_on_keyframes_only, voxel_size=args.voxel_size,
        truncation=args.truncation, block_count=args.block_count, min_weight=args.min_weight,
        batch_size=args.batch_size, size=args.size, max_frames=args.frames, recording=args.recording,
        spawn=args.spawn, appearance=args.appearance, appearance_every=args.appearance_every, evaluate=args.evaluate, progress=args.progress,
    )
    summary = reconstruct(cfg)
    outs = summary["outputs"]
    print(f"{summary['frames']} frames ({summary['keyframes']} fused) in {summary['total_s']:.1f} s "
          f"({summary['frames_per_s']:.1f} frames/s); depth {summary['depth_source']}, poses {summary['pose_source']}")
    print(f"mesh:       {outs['mesh.ply']} ({summary['mesh']['vertices']} vertices, {summary['mesh']['faces']} faces)")
    print(f"points:     {outs['points.ply']}")
    print(f"trajectory: {outs['trajectory.txt']}")
    if "recording.rrd" in outs:
        print(f"recording:  {outs['recording.rrd']}  (view with: rerun {outs['recording.rrd']})")
    mesh_eval = summary.get("evaluation", {}).get("mesh")
    if mesh_eval:
        print("mesh vs GT: accuracy {:.3f} mm, completeness {} mm".format(
            mesh_eval["accuracy_mm"], f"{mesh_eval['completeness_mm']:.3f}" if "completeness_mm" in mesh_eval else "n/a"))
    print(f"summary:    {outs['summary.json']}")
    return 0
