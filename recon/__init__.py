"""recon: self-supervised endoscopic depth, ego-motion and 3D reconstruction (AF-SfMLearner)."""

__version__ = "0.1.0"
