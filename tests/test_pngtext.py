"""PNG text chunks (recon.pngtext): written after cv2.imencode, read back by Pillow and by a
hand-written chunk walk that checks every CRC (independent of recon's reader)."""

import struct
import zlib
from io import BytesIO

import cv2
import numpy as np
import pytest
from PIL import Image

from recon.pngtext import add_png_text, png_text


def _chunks(png: bytes) -> list[tuple[bytes, bytes]]:
    """(type, data) of every chunk, asserting the signature and each chunk's CRC-32."""
    assert png[:8] == b"\x89PNG\r\n\x1a\n"
    out, pos = [], 8
    while pos < len(png):
        n = int.from_bytes(png[pos:pos + 4], "big")
        kind, data = png[pos + 4:pos + 8], png[pos + 8:pos + 8 + n]
        (crc,) = struct.unpack(">I", png[pos + 8 + n:pos + 12 + n])
        assert crc == zlib.crc32(kind + data), kind
        out.append((kind, data))
        pos += 12 + n
    return out


def test_text_chunks_are_read_by_pillow_and_keep_the_pixels():
    steps = (np.arange(12 * 16, dtype=np.uint16).reshape(12, 16) * 300)
    ok, buf = cv2.imencode(".png", steps)
    assert ok
    png = add_png_text(buf, {"depth unit": "0.01 mm", "Description": "depth = value x 0.01 mm; 0 = no depth"})
    chunks = _chunks(png)
    assert chunks[0][0] == b"IHDR" and chunks[-1][0] == b"IEND"
    assert (b"tEXt", b"depth unit\x000.01 mm") in chunks  # keyword, NUL, text (PNG spec 11.3.4.3)
    im = Image.open(BytesIO(png))
    im.load()
    assert im.text == {"depth unit": "0.01 mm", "Description": "depth = value x 0.01 mm; 0 = no depth"}
    np.testing.assert_array_equal(cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_UNCHANGED), steps)
    assert png_text(png) == im.text and png_text(buf.tobytes()) == {}


def test_bad_keywords_and_non_pngs_are_refused():
    ok, buf = cv2.imencode(".png", np.zeros((2, 2), np.uint8))
    for key in ("", " lead", "a  b", "x" * 80):
        with pytest.raises(ValueError, match="keyword"):
            add_png_text(buf, {key: "t"})
    with pytest.raises(ValueError, match="Latin-1"):
        add_png_text(buf, {"unit": "\u2009mm"})
    with pytest.raises(ValueError, match="not a PNG"):
        add_png_text(b"GIF89a....", {"unit": "mm"})
