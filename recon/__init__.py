"""recon: self-supervised endoscopic depth, ego-motion and 3D reconstruction (AF-SfMLearner).

    import recon
    depth = recon.predict_depth(image)                         # see recon.api
    summary = recon.reconstruct("clip.mp4", intrinsics="K.txt")

``predict_depth`` and ``reconstruct`` are ``recon.api``'s functions, imported on first use so
that ``import recon`` stays light (``help(recon.predict_depth)`` shows their own signature and
docstring).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from recon.version import __version__

__all__ = ["__version__", "predict_depth", "reconstruct"]

if TYPE_CHECKING:  # for IDEs and type checkers: the real signatures
    from recon.api import predict_depth, reconstruct


def __getattr__(name: str):
    if name in ("predict_depth", "reconstruct"):
        from recon import api

        return getattr(api, name)
    raise AttributeError(f"module 'recon' has no attribute {name!r}")
