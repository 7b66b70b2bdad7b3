"""`recon info` (not implemented yet)."""

HELP = "(not implemented yet)"


def add_arguments(parser) -> None:
    pass


def run(args) -> int:
    from recon.errors import ReconError

    raise ReconError("`recon info` is not implemented yet")
