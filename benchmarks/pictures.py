"""The README's pictures of ``homog align``'s merges: a synthetic exposure bracket (+-2 EV) and its
exposure fusion, a synthetic focus stack and its focus merge, each a strip of the input frames
and the result (``python benchmarks/pictures.py``, writes ``docs/images/``)."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from homog_cli.align import merge_frames, output_canvas, register_stack, warped_frames  # noqa: E402
from homog_cli.config import AlignConfig, Config  # noqa: E402
from homog_cli.synthetic.stacks import render_stack  # noqa: E402

#: Width of each tile of a strip (px).
TILE = 300


def strip(kind: str, kwargs: dict, merge: str, path: Path) -> None:
    import cv2

    stack = render_stack(kind, **kwargs)
    frames = [stack.frame(k) for k in range(len(stack))]
    cfg = Config(align=AlignConfig(crop=True))
    reg = register_stack(frames, cfg)
    T, size = output_canvas(reg, crop=True)
    aligned = [img for _, img in warped_frames(frames, reg, T, size)]
    merged = merge_frames(aligned, merge)
    tiles = [f[..., :3] for f in aligned] + [merged[..., :3]]
    h = round(TILE * size[1] / size[0])
    row = [cv2.resize(np.ascontiguousarray(t), (TILE, h), interpolation=cv2.INTER_AREA) for t in tiles]
    gap = np.full((h, 6, 3), 255, np.uint8)
    parts = []
    for k, t in enumerate(row):
        parts += [t] + ([gap] if k < len(row) - 1 else [])
    picture = np.concatenate(parts, axis=1)
    path.parent.mkdir(parents=True, exist_ok=True)
    ok, buf = cv2.imencode(".jpg", picture, [cv2.IMWRITE_JPEG_QUALITY, 82])
    path.write_bytes(buf.tobytes())
    print(f"wrote {path} ({len(buf) // 1024} KB)")


def main():
    out = ROOT / "docs" / "images"
    strip("bracket", {"frames": 3, "rng": 3, "ev": 2.0}, "exposure", out / "align-bracket.jpg")
    strip("focus", {"frames": 3, "rng": 4}, "focus", out / "align-focus.jpg")


if __name__ == "__main__":
    main()
