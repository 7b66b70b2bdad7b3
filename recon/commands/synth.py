"""`recon synth`: write a synthetic endoscopy sequence with exact ground truth."""

HELP = "generate a synthetic endoscopy sequence with exact GT depth, poses and mesh"
DESCRIPTION = (
    "Render a synthetic endoscopy sequence (Open3D ray casting) with exact ground truth and write it "
    "in the SCARED layout: RGB frames, per-pixel XYZ (mm) TIFFs, per-frame camera-pose JSON, "
    "endoscope_calibration.yaml, gt_mesh.ply (mm, first camera's frame) and sequence.json. "
    "Intrinsics: fx = 0.82 W, fy = 1.02 H, principal point at the centre. Deterministic per --seed. "
    "--format video writes only clip.mp4 and K.txt instead: an input like a user's own video, without GT "
    "(--gt-dir keeps the same frames' SCARED tree elsewhere for evaluation)."
)


def add_arguments(parser) -> None:
    from recon.cliargs import add_config_arguments
    from recon.synth import SynthOptions

    add_config_arguments(parser, SynthOptions)


def run(args) -> int:
    import json
    import sys
    import time
    from pathlib import Path

    from recon.cliargs import config_from_args
    from recon.synth import SynthOptions, generate
    from recon.synth.writer import VIDEO_FPS

    opts = config_from_args(SynthOptions, args)
    cfg = opts.synth_config()
    width, height = cfg.width, cfg.height
    start = time.perf_counter()

    def say(notice: str) -> None:  # what --overwrite replaced
        print(f"NOTICE: {notice}", file=sys.stderr)

    out = generate(cfg, opts.out, progress=opts.progress, overwrite=opts.overwrite, output_format=opts.output_format,
                   gt_dir=opts.gt_dir, intermediates=opts.intermediates, say=say)
    what = f"{cfg.frames} frames {width}x{height}, scene {cfg.scene}, lighting {cfg.lighting}, seed {cfg.seed}"
    took = f"{time.perf_counter() - start:.1f} s"
    if opts.output_format == "video":
        print(f"wrote {out / 'clip.mp4'} and {out / 'K.txt'} (no GT) in {took}: {what}, {VIDEO_FPS:g} fps")
        if opts.gt_dir is None:
            return 0
        tree = Path(opts.gt_dir)
        print(f"  GT of the same frames: {tree} ({cfg.layout} layout)")
    else:
        tree = out
        print(f"wrote {out} ({cfg.layout} layout) in {took}: {what}")
    meta = json.loads((tree / "sequence.json").read_text())
    d, tr, rot = meta["depth_mm"], meta["translation_mm_per_frame"], meta["rotation_deg_per_frame"]
    print(f"  depth {d['min']:.1f}-{d['max']:.1f} mm (median {d['median_of_frame_medians']:.1f}), "
          f"valid pixels >= {100 * meta['valid_fraction_min']:.1f}%; motion per frame "
          f"{tr['median']:.2f} mm (max {tr['max']:.2f}), {rot['median']:.2f} deg (max {rot['max']:.2f})")
    if "intermediates" in meta:
        print(f"  GT intermediates: {meta['intermediates']['pairs']} pair files in {tree / 'intermediates'}")
    return 0
