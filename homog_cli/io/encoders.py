"""Encoders OpenCV does not have: a grey + alpha PNG, and TIFFs whose alpha is tagged as alpha
(grey + alpha, RGBA). :func:`homog_cli.io.images.encode_image` chooses them by shape and
extension."""

from __future__ import annotations

import numpy as np

__all__ = ["_png_grey_alpha", "_tiff_with_alpha"]


def _png_grey_alpha(image: np.ndarray, level: int) -> bytes:
    """A grey + alpha PNG (colour type 4, 8 or 16 bits), which OpenCV's encoder does not write:
    each row filtered by "up", zlib at ``level`` (PNG specification, ISO/IEC 15948)."""
    import struct
    import zlib

    h, w, _ = image.shape
    depth = 16 if image.dtype == np.uint16 else 8
    data = np.ascontiguousarray(image, dtype=">u2" if depth == 16 else np.uint8).view(np.uint8).reshape(h, -1)
    up = data.copy()
    up[1:] = data[1:] - data[:-1]  # the "up" filter, modulo 256
    raw = np.concatenate([np.full((h, 1), 2, np.uint8), up], axis=1).tobytes()

    def chunk(kind: bytes, body: bytes) -> bytes:
        return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body) & 0xFFFFFFFF)

    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, depth, 4, 0, 0, 0))
            + chunk(b"IDAT", zlib.compress(raw, max(1, level))) + chunk(b"IEND", b""))


def _tiff_with_alpha(image: np.ndarray) -> bytes:
    """A TIFF of grey + alpha or BGRA pixels (written as RGBA) whose last sample is tagged as
    unassociated alpha (ExtraSamples = 2), 8 or 16 bits, Deflate in strips of 64 rows: OpenCV's
    encoder writes neither grey + alpha nor the tag (other programs then see a fourth colour, and
    libtiff warns). TIFF 6.0, with the Adobe Deflate compression of the TIFF Technical Note 2;
    little-endian, the IFD after the strips."""
    import struct
    import zlib

    h, w, c = image.shape
    if c == 4:
        image = image[..., [2, 1, 0, 3]]  # BGRA -> RGBA
    depth = 16 if image.dtype == np.uint16 else 8
    data = np.ascontiguousarray(image, dtype="<u2" if depth == 16 else np.uint8).view(np.uint8).reshape(h, -1)
    rows = 64
    # Deflate level 1: a 640x480 RGBA frame in 0.03 s instead of 0.11 s at level 6, 5% larger.
    strips = [zlib.compress(data[r:r + rows].tobytes(), 1) for r in range(0, h, rows)]
    body = bytearray(b"II*\x00\x00\x00\x00\x00")
    offsets = []
    for strip in strips:
        offsets.append(len(body))
        body += strip
        if len(body) % 2:
            body += b"\x00"
    extra = bytearray()
    base = len(body)

    def out_of_line(fmt: str, values) -> int:
        nonlocal extra
        at = base + len(extra)
        extra += struct.pack(f"<{len(values)}{fmt}", *values)
        if len(extra) % 2:
            extra += b"\x00"
        return at

    def value(ty: int, values: list) -> int:
        """An entry's value field: inline when it fits in 4 bytes, else the offset of the values."""
        size = {3: 2, 4: 4}[ty] * len(values)
        if size <= 4:
            return int.from_bytes(struct.pack(f"<{len(values)}{'H' if ty == 3 else 'I'}", *values).ljust(4, b"\x00"),
                                  "little")
        return out_of_line("H" if ty == 3 else "I", values)

    n = len(strips)
    entries = [(256, 4, [w]), (257, 4, [h]), (258, 3, [depth] * c), (259, 3, [8]), (262, 3, [2 if c == 4 else 1]),
               (273, 4, offsets), (277, 3, [c]), (278, 4, [rows]), (279, 4, [len(x) for x in strips]),
               (284, 3, [1]), (338, 3, [2]), (339, 3, [1] * c)]
    fields = [(tag, ty, len(vals), value(ty, vals)) for tag, ty, vals in entries]
    ifd_at = base + len(extra)
    ifd = struct.pack("<H", len(fields)) + b"".join(struct.pack("<HHII", *f) for f in fields) + struct.pack("<I", 0)
    struct.pack_into("<I", body, 4, ifd_at)
    assert n == len(offsets)
    return bytes(body + extra + ifd)
