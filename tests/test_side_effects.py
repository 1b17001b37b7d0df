"""A library call leaves its host process as it found it: Pillow's decompression-bomb guard,
OpenCV's thread count, its log level and its random generator, after an estimate, a batch with
one worker and a stitch (in a fresh process, so that nothing else has touched them)."""

import subprocess
import pytest
import sys

CODE = r"""
import sys, tempfile
from pathlib import Path
import cv2, numpy as np, PIL.Image

from homog_cli.batch import run_batch
from homog_cli.config import Config, MatchConfig, PipelineConfig
from homog_cli.io import load_image, read_manifest, write_image, write_manifest
from homog_cli.mosaic import stitch_images
from homog_cli.pipeline import align_pair
from homog_cli.synthetic import render_scene, render_strip

# The inputs first (the bundled textures load through Pillow too).
d = Path(tempfile.mkdtemp())
scene = render_scene("easy", rng=3)
write_image(d / "a.png", scene.image_a)
write_image(d / "b.png", scene.image_b)
strip = render_strip(2, "easy", rng=6, texture="astronaut")

# The host's own settings, deliberately unusual: a small bomb guard (640x480 is over twice it),
# three OpenCV threads, OpenCV's warnings on, and its generator at a known state.
PIL.Image.MAX_IMAGE_PIXELS = 1000
cv2.setNumThreads(3)
cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_WARNING)
cv2.setRNGSeed(1234)

a, b = load_image(d / "a.png").pixels, load_image(d / "b.png").pixels  # through Pillow's header check
# FLANN (its trees draw from OpenCV's generator) and no escalation, to stay quick.
cfg = Config(matching=MatchConfig(matcher="flann"), pipeline=PipelineConfig(escalate=False))
pair = align_pair(a, b, cfg, rng=0)
assert pair.verdict == "ok", pair.quality.reasons
write_manifest(d / "m.csv", [{"id": "p", "a": "a.png", "b": "b.png"}])
summary = run_batch(read_manifest(d / "m.csv"), cfg, d / "out", workers=1)
assert summary.failed == 0
stitch_images(strip.images, cfg, reference=0)

changed = []
if PIL.Image.MAX_IMAGE_PIXELS != 1000:
    changed.append(f"Pillow's guard {PIL.Image.MAX_IMAGE_PIXELS}")
if cv2.getNumThreads() != 3:
    changed.append(f"OpenCV threads {cv2.getNumThreads()}")
if cv2.utils.logging.getLogLevel() != cv2.utils.logging.LOG_LEVEL_WARNING:
    changed.append(f"OpenCV log level {cv2.utils.logging.getLogLevel()}")
x = np.zeros(4); cv2.randu(x, 0, 1)
cv2.setRNGSeed(1234)
y = np.zeros(4); cv2.randu(y, 0, 1)
if not np.array_equal(x, y):
    changed.append("OpenCV's random generator")
assert not changed, changed
print("unchanged")
"""


@pytest.mark.slow
def test_a_library_call_leaves_the_host_process_as_it_found_it():
    res = subprocess.run([sys.executable, "-c", CODE], capture_output=True, text=True, timeout=300)
    assert res.returncode == 0 and "unchanged" in res.stdout, res.stderr[-2000:]
