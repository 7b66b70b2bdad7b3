"""`recon adapt`: fine-tune weights on a video, self-supervised (no GT), and write the checkpoint."""

HELP = "fine-tune the networks on a video (self-supervised, no GT) and write the adapted weights"
DESCRIPTION = (
    "Fine-tune DepthNet and PoseNet (by default) of the given weights on the input video with the training "
    "objective, holding out every N-th frame as a target to measure the photometric error before and after. "
    "The adapted weights are written to --out only if the held-out error drops and the depth consistency "
    "does not worsen; otherwise the command says so and writes nothing (exit status 1). Use the file with "
    "recon run --weights. No ground truth is read. An earlier adaptation of the same frames with the same "
    "settings and weights is reused from $RECON_CACHE/adapt (default ~/.cache/recon/adapt)."
)
EPILOG = ("example:\n  recon adapt --sequence clip.mp4 --intrinsics K.txt --out clip-adapted.ckpt\n"
          "  recon run --sequence clip.mp4 --intrinsics K.txt --weights clip-adapted.ckpt")


def add_arguments(parser) -> None:
    import argparse

    from pipelines.adapt_config import AdaptCommandConfig
    from recon.cliargs import add_config_arguments

    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.epilog = EPILOG
    add_config_arguments(parser, AdaptCommandConfig, {"adaptation": "adaptation", "bad_frames": "broken frames"})


def run(args) -> int:
    import json

    from pipelines.adapt_config import AdaptCommandConfig
    from recon.cliargs import config_from_args
    from recon.errors import ReconError

    cfg = config_from_args(AdaptCommandConfig, args)
    if not cfg.sequence:
        raise ReconError("give --sequence VIDEO_OR_SPEC (a video file with --intrinsics, an image folder or a spec)")
    if not cfg.out:
        raise ReconError("give --out WEIGHTS.ckpt: where to write the adapted checkpoint")
    from pipelines.adapt import run_adapt_command

    outcome = run_adapt_command(cfg, say=print)
    print(json.dumps(outcome.to_dict(), indent=2))
    return 0 if outcome.accepted else 1
