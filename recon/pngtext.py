"""PNG text chunks (``tEXt``), so that an image file can say what its pixels mean.

OpenCV writes no text chunks, so ``add_png_text`` inserts them into an encoded PNG (the bytes
of ``cv2.imencode``) right after the IHDR chunk; ``png_text`` reads them back. A tEXt chunk is
``length (4 bytes, big-endian) | b"tEXt" | keyword | 0 | text | CRC-32 of type + data``, with
the keyword 1-79 printable Latin-1 characters and the text Latin-1 (PNG spec, 11.3.4.3).
Readers that do not know a chunk skip it (it is ancillary), so the pixels read as before.
"""

from __future__ import annotations

import struct
import zlib

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_IHDR_END = len(PNG_SIGNATURE) + 4 + 4 + 13 + 4  # signature, then IHDR: length, type, 13 bytes, CRC


def _chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)


def text_chunk(keyword: str, text: str) -> bytes:
    """One ``tEXt`` chunk; ValueError for a keyword or text PNG does not allow."""
    if not 1 <= len(keyword) <= 79 or keyword != keyword.strip() or "  " in keyword:
        raise ValueError(f"PNG text keyword {keyword!r}: 1-79 characters, no leading, trailing or double spaces")
    try:
        key, value = keyword.encode("latin-1"), text.encode("latin-1")
    except UnicodeEncodeError:
        raise ValueError(f"PNG text {keyword!r}: {text!r}: tEXt holds Latin-1 text only") from None
    if any(b < 32 or 126 < b < 161 for b in key) or b"\0" in value:
        raise ValueError(f"PNG text keyword {keyword!r}: printable Latin-1 only; no NUL in the text")
    return _chunk(b"tEXt", key + b"\0" + value)


def add_png_text(png: bytes, entries: dict[str, str]) -> bytes:
    """The PNG ``png`` (bytes of an encoded file) with one ``tEXt`` chunk per ``entries`` item
    (keyword -> text), inserted after IHDR; the image data is unchanged."""
    png = bytes(png)
    if not png.startswith(PNG_SIGNATURE) or png[12:16] != b"IHDR":
        raise ValueError("add_png_text: not a PNG (no signature / IHDR chunk first)")
    chunks = b"".join(text_chunk(k, v) for k, v in entries.items())
    return png[:_IHDR_END] + chunks + png[_IHDR_END:]


def png_text(png: bytes) -> dict[str, str]:
    """keyword -> text of the ``tEXt`` chunks of an encoded PNG (bytes); {} without any."""
    png = bytes(png)
    if not png.startswith(PNG_SIGNATURE):
        raise ValueError("png_text: not a PNG (no signature)")
    out, pos = {}, len(PNG_SIGNATURE)
    while pos + 8 <= len(png):
        (n,), kind = struct.unpack(">I", png[pos:pos + 4]), png[pos + 4:pos + 8]
        data = png[pos + 8:pos + 8 + n]
        if kind == b"tEXt" and b"\0" in data:
            key, value = data.split(b"\0", 1)
            out[key.decode("latin-1")] = value.decode("latin-1")
        if kind == b"IEND":
            break
        pos += 12 + n
    return out
