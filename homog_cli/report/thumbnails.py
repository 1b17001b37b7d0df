"""The report's pictures, drawn from each record's H (no re-estimation): a checkerboard of a warped
into b, small for the table and larger for a click; the two inputs side by side for a failed pair;
nothing, and the reason, for images that cannot be read any more.

The warp runs at thumbnail size: with ``S_a``, ``S_b`` the scalings of a and b to their thumbnails,
``S_b H S_a^-1`` maps the small a into the small b, so a 27 MP pair costs its decoding, not a full
size warp. JPEG at quality 75: 6.9-15.3 KB a thumbnail at 256 px, 24-68 KB at 768 px (the synthetic suite).
"""

from __future__ import annotations

import numpy as np

from ..errors import HomogError
from ..geometry import pixel_scale

#: Long side of the table's thumbnails and of the picture a click opens, px.
THUMB_SIDE, LARGE_SIDE = 256, 768
JPEG_QUALITY = 75


def _scaled(img: np.ndarray, side: int) -> tuple[np.ndarray, float]:
    import cv2

    h, w = img.shape[:2]
    s = min(1.0, side / max(h, w))
    if s < 1.0:
        img = cv2.resize(img, (max(1, round(w * s)), max(1, round(h * s))), interpolation=cv2.INTER_AREA)
    return img, s


def _side_by_side(a: np.ndarray, b: np.ndarray, side: int) -> np.ndarray:
    """a and b at one height, side by side, the whole at most ``side`` px wide and 3/4 of it high."""
    import cv2

    from ..features import to_bgr8

    aspect = a.shape[1] / a.shape[0] + b.shape[1] / b.shape[0]  # width of the pair per unit of height
    height = max(1, int(min(0.75 * side, (side - 6) / aspect)))
    parts = []
    for img in (to_bgr8(a), to_bgr8(b)):
        s = height / img.shape[0]
        parts.append(cv2.resize(img, (max(1, round(img.shape[1] * s)), height), interpolation=cv2.INTER_AREA))
    gap = np.full((height, 6, 3), 255, np.uint8)
    return np.hstack([parts[0], gap, parts[1]])


def _overlay_small(a: np.ndarray, b: np.ndarray, H, side: int) -> np.ndarray:
    from ..compose import overlay

    b_s, sb = _scaled(b, side)
    a_s, sa = _scaled(a, 2 * side)  # finer than b's copy, so that the warp does not alias
    S_a, S_b = pixel_scale(sa), pixel_scale(sb)
    H_s = S_b @ np.asarray(H, np.float64) @ np.linalg.inv(S_a)
    return overlay(a_s, b_s, H_s, tile=max(8, side // 12))


def _jpeg(img: np.ndarray) -> bytes:
    import cv2

    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
    if not ok:  # cannot happen for a BGR uint8 image; said rather than written empty
        raise HomogError("cannot encode a thumbnail as JPEG")
    return buf.tobytes()


def draw_pictures(row: dict, max_pixels: int = 100_000_000) -> tuple[bytes | None, bytes | None, str, str]:
    """``(thumbnail, large, kind, note)`` for one report row: JPEG bytes (None when the images
    cannot be read any more), ``kind`` ``overlay`` / ``inputs`` / ``missing``, and a note saying
    what is shown or why nothing is."""
    from ..io import load_image, read_image

    try:
        if row.get("overlay"):  # the batch saved one (--save-overlays): no warp needed
            ov = read_image(row["overlay"], max_pixels)
            return _jpeg(_scaled(ov, THUMB_SIDE)[0]), _jpeg(_scaled(ov, LARGE_SIDE)[0]), "overlay", \
                "the overlay the batch saved (checkerboard of a warped into b)"
        if not row.get("a") or not row.get("b"):
            return None, None, "missing", "no images recorded for this pair"
        ignore = {k: not (row["images"].get(k) or {}).get("orientation_applied", True) for k in ("a", "b")}
        a = load_image(row["a"], max_pixels, ignore_orientation=ignore["a"]).pixels
        b = load_image(row["b"], max_pixels, ignore_orientation=ignore["b"]).pixels
    except HomogError as exc:
        return None, None, "missing", str(exc).splitlines()[0]
    if row.get("H") is None:
        return (_jpeg(_side_by_side(a, b, THUMB_SIDE)), _jpeg(_side_by_side(a, b, LARGE_SIDE)), "inputs",
                "the two inputs (no H: the pair failed)")
    return (_jpeg(_overlay_small(a, b, row["H"], THUMB_SIDE)), _jpeg(_overlay_small(a, b, row["H"], LARGE_SIDE)),
            "overlay", "checkerboard of a warped into b by the recorded H")
