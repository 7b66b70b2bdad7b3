"""The Python API as help() and IDEs show it, and its input checks."""

from __future__ import annotations

import pydoc

import numpy as np
import pytest

import recon
from recon.errors import ReconError


def test_help_shows_the_real_signature_and_docstring():
    text = pydoc.render_doc(recon.predict_depth, renderer=pydoc.plaintext)
    assert "weights" in text and "(H, W, 3) RGB" in text and "See recon.api" not in text
    assert "intrinsics" in pydoc.render_doc(recon.reconstruct, renderer=pydoc.plaintext)


def test_float_image_in_0_255_is_refused():
    img = np.random.default_rng(0).uniform(0, 255, (64, 80, 3)).astype(np.float32)
    with pytest.raises(ReconError, match="0-255"):
        recon.predict_depth(img)


def test_float_image_in_unit_range_equals_the_uint8_image():
    u8 = np.random.default_rng(1).integers(0, 256, (64, 80, 3), dtype=np.uint8)
    a = recon.predict_depth(u8, precision="fp32")
    b = recon.predict_depth(u8.astype(np.float32) / 255.0, precision="fp32")
    np.testing.assert_allclose(a, b, rtol=1e-6)
