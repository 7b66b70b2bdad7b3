"""recon: self-supervised endoscopic depth, ego-motion and 3D reconstruction (AF-SfMLearner).

    import recon
    depth = recon.predict_depth(image)                         # see recon.api
    summary = recon.reconstruct("clip.mp4", intrinsics="K.txt")
"""

from recon.version import __version__  # noqa: F401


def predict_depth(*args, **kwargs):
    """See ``recon.api.predict_depth`` (imported on first use: ``import recon`` stays light)."""
    from recon.api import predict_depth as _f

    return _f(*args, **kwargs)


def reconstruct(*args, **kwargs):
    """See ``recon.api.reconstruct``."""
    from recon.api import reconstruct as _f

    return _f(*args, **kwargs)
