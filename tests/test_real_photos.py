"""Real photos end to end: EXIF orientation, registration resolution, output encoding."""

import io
import json

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from homog_cli.cli import main
from homog_cli.config import Config, FeatureConfig
from homog_cli.geometry import corner_error, pixel_scale
from homog_cli.io import apply_orientation, load_image
from homog_cli.pipeline import align_pair, working_config
from homog_cli.synthetic import render_scene, scene_seed


def _jpeg_with_exif(pixels_bgr: np.ndarray, exif_payload: bytes | None = None, orientation: int | None = None,
                    quality: int = 95) -> bytes:
    from PIL import Image

    im = Image.fromarray(cv2.cvtColor(pixels_bgr, cv2.COLOR_BGR2RGB))
    buf = io.BytesIO()
    if orientation is not None:
        exif = Image.Exif()
        exif[0x0112] = orientation
        im.save(buf, "JPEG", quality=quality, exif=exif.tobytes())
        return buf.getvalue()
    im.save(buf, "JPEG", quality=quality)
    data = buf.getvalue()
    if exif_payload is None:
        return data
    payload = b"Exif\x00\x00" + exif_payload
    return data[:2] + b"\xff\xe1" + (len(payload) + 2).to_bytes(2, "big") + payload + data[2:]


@pytest.mark.parametrize("orientation", range(1, 9))
def test_orientations_match_pillows_exif_transpose(orientation):
    from PIL import Image, ImageOps

    stored = np.arange(5 * 7 * 3, dtype=np.uint8).reshape(5, 7, 3)
    exif = Image.Exif()
    exif[0x0112] = orientation
    im = Image.fromarray(stored)
    im.info["exif"] = exif.tobytes()
    im.getexif()[0x0112] = orientation
    expected = np.asarray(ImageOps.exif_transpose(im))
    assert np.array_equal(apply_orientation(stored, orientation), expected)


def test_a_phone_jpeg_stored_sideways_is_aligned_in_the_frame_the_user_sees(tmp_path):
    scene = render_scene("easy", rng=scene_seed(4, 0))
    # A phone held upright stores the picture turned a quarter left and tags it Orientation=6
    # (turn it a quarter right to display it): what the user sees is scene.image_a.
    stored = np.ascontiguousarray(np.rot90(scene.image_a, k=1))
    pa, pb = tmp_path / "a.jpg", tmp_path / "b.png"
    pa.write_bytes(_jpeg_with_exif(stored, orientation=6))
    cv2.imwrite(str(pb), scene.image_b)
    li = load_image(pa)
    assert li.orientation == 6 and li.orientation_applied and li.pixels.shape[:2] == (480, 640)
    assert li.stored_size == (480, 640)
    res = CliRunner().invoke(main, ["estimate", str(pa), str(pb), "--json", "--no-escalate"])
    assert res.exit_code == 0, res.output
    d = json.loads(res.stdout)
    err = corner_error(np.array(d["H"]), scene.H, 640, 480)
    assert err < 0.3, err  # measured 0.07 px (JPEG quality 95)
    assert d["images"]["a"]["orientation"] == 6 and d["images"]["a"]["orientation_applied"] is True
    assert d["images"]["b"]["orientation"] == 1 and d["images"]["b"]["orientation_applied"] is False
    # --ignore-orientation keeps the stored frame: image a is then 480 wide and 640 high.
    res = CliRunner().invoke(main, ["estimate", str(pa), str(pb), "--json", "--no-escalate", "--ignore-orientation"])
    d2 = json.loads(res.stdout)
    assert d2["images"]["a"]["orientation_applied"] is False and d2["size_a"] == [480, 640]


@pytest.mark.parametrize("payload", [
    b"MM\x00\x2a\x00\x00\x00\x08\xff\xff" + b"\x01\x12\x00\x03" * 3,  # an IFD that claims 65535 entries
    b"MM\x00\x2a\xff\xff\xff\xf0",  # an IFD offset beyond the block
    b"XX\x00\x2a\x00\x00\x00\x08",  # no byte order
], ids=["entries", "offset", "order"])
def test_a_corrupt_exif_block_is_ignored(tmp_path, payload):
    scene = render_scene("easy", rng=scene_seed(4, 0))
    pa, pb = tmp_path / "a.jpg", tmp_path / "b.png"
    pa.write_bytes(_jpeg_with_exif(scene.image_a, exif_payload=payload))
    cv2.imwrite(str(pb), scene.image_b)
    res = CliRunner().invoke(main, ["estimate", str(pa), str(pb), "--json", "--no-escalate"])
    assert res.exit_code == 0, res.output
    assert json.loads(res.stdout)["images"]["a"]["orientation"] == 1


def test_an_exif_block_that_cannot_be_read_warns_and_goes_on(tmp_path, monkeypatch):
    from PIL import Image

    scene = render_scene("easy", rng=scene_seed(4, 0))
    pa = tmp_path / "a.jpg"
    pa.write_bytes(_jpeg_with_exif(scene.image_a, orientation=6))

    def broken(self):
        raise SyntaxError("planted: corrupt EXIF")

    monkeypatch.setattr(Image.Image, "getexif", broken)
    res = CliRunner().invoke(main, ["estimate", str(pa), str(pa), "--json", "--no-escalate"])
    assert res.exit_code == 0, res.output
    assert "EXIF block ignored" in res.stderr
    assert json.loads(res.stdout)["images"]["a"]["orientation"] == 1


def test_an_invalid_orientation_value_warns(tmp_path):
    scene = render_scene("easy", rng=scene_seed(4, 0))
    pa, pb = tmp_path / "a.jpg", tmp_path / "b.png"
    pa.write_bytes(_jpeg_with_exif(scene.image_a, exif_payload=(
        b"MM\x00\x2a\x00\x00\x00\x08\x00\x01\x01\x12\x00\x03\x00\x00\x00\x01\x00\x09\x00\x00\x00\x00\x00\x00")))
    cv2.imwrite(str(pb), scene.image_b)
    li = load_image(pa)
    assert li.orientation == 1 and not li.orientation_applied
    res = CliRunner().invoke(main, ["estimate", str(pa), str(pb), "--json", "--no-escalate"])
    assert res.exit_code == 0, res.output
    assert "EXIF orientation 9 is not 1-8; ignored" in res.stderr


def test_png_orientation_is_read_without_decoding_the_pixels(tmp_path, monkeypatch):
    # An eXIf chunk before the image data (where the PNG specification puts it) is honoured, and
    # reading the header never decodes the image (Pillow's getexif() did, for every PNG).
    from PIL import Image, ImageFile

    from homog_cli.io import image_header

    pix = np.zeros((20, 30, 3), np.uint8)
    pix[:5, :5] = 255
    exif = Image.Exif()
    exif[0x0112] = 6
    buf = io.BytesIO()
    Image.fromarray(pix).save(buf, format="PNG", exif=exif.tobytes())
    data = buf.getvalue()
    assert data.find(b"eXIf") < data.find(b"IDAT")
    (tmp_path / "o.png").write_bytes(data)
    plain = tmp_path / "plain.png"
    cv2.imwrite(str(plain), pix)

    def no_decoding(self, *a, **k):
        raise AssertionError("the header check decoded the pixels")

    monkeypatch.setattr(ImageFile.ImageFile, "load", no_decoding)
    assert image_header(tmp_path / "o.png")[2] == 6
    assert image_header(plain)[2] == 1
    monkeypatch.undo()
    li = load_image(tmp_path / "o.png")
    assert li.orientation == 6 and li.pixels.shape[:2] == (30, 20)
    assert li.pixels[:5, -5:].min() == 255  # the stored top-left corner is now top-right


def _upscaled(scene, f: int = 2):
    """The scene at ``f`` times its size (pixel centres kept: x' = f x + (f - 1) / 2)."""
    up = lambda im: cv2.resize(im, (im.shape[1] * f, im.shape[0] * f), interpolation=cv2.INTER_CUBIC)
    S = pixel_scale(f, f)
    return up(scene.image_a), up(scene.image_b), S @ scene.H @ np.linalg.inv(S)


def test_registration_resolution_keeps_full_resolution_precision():
    scene = render_scene("medium", rng=scene_seed(2, 0))
    a, b, H = _upscaled(scene)  # 1280 x 960 = 1.2 MP
    full = align_pair(a, b, Config(features=FeatureConfig(work_megapixels=0)), rng=0)
    work = align_pair(a, b, Config(features=FeatureConfig(work_megapixels=0.3)), rng=0)
    assert full.work_scale == (1.0, 1.0)
    assert work.work_scale[0] == pytest.approx(np.sqrt(0.3e6 / (1280 * 960)), rel=0.01)
    assert work.verdict == "ok" and work.detector.endswith("+track")
    e_full, e_work = corner_error(full.H, H, 1280, 960), corner_error(work.H, H, 1280, 960)
    # measured: 0.026 px at full size, 0.027 px at 0.3 MP
    assert e_work < 0.08 and e_work < e_full + 0.03, (e_full, e_work)


def test_the_feature_stage_is_judged_at_its_working_scale():
    from homog_cli.features import Keypoints

    k = lambda s: Keypoints(np.zeros((0, 2)), np.zeros(0), np.zeros((0, 128), np.float32), False, s)
    cfg = Config()
    assert working_config(cfg, k(1.0), k(1.0)) is cfg
    w = working_config(cfg, k(0.25), k(0.5))
    assert w.robust.threshold == pytest.approx(cfg.robust.threshold / 0.25)
    assert w.quality.max_uncertainty == pytest.approx(cfg.quality.max_uncertainty / 0.25)


def test_cli_work_megapixels_is_recorded(tmp_path):
    scene = render_scene("easy", rng=scene_seed(4, 0))
    pa, pb = tmp_path / "a.png", tmp_path / "b.png"
    cv2.imwrite(str(pa), scene.image_a)
    cv2.imwrite(str(pb), scene.image_b)
    res = CliRunner().invoke(main, ["estimate", str(pa), str(pb), "--json", "--no-escalate", "--work-megapixels",
                                    "0.1"])
    assert res.exit_code == 0, res.output
    d = json.loads(res.stdout)
    assert d["work_scale"][0] == pytest.approx(np.sqrt(0.1e6 / (640 * 480)), rel=0.01)
    assert d["config"]["features"]["work_megapixels"] == 0.1
    assert corner_error(np.array(d["H"]), scene.H, 640, 480) < 0.15  # measured 0.04 px
    bad = CliRunner().invoke(main, ["estimate", str(pa), str(pb), "--work-megapixels", "-1"])
    assert bad.exit_code == 2 and "work_megapixels" in bad.stderr


def test_png_outputs_are_lossless_at_the_fast_level(tmp_path):
    from homog_cli.io import PNG_COMPRESSION, read_image, write_image

    img = np.random.default_rng(0).integers(0, 256, (64, 80, 4), dtype=np.uint8)
    write_image(tmp_path / "x.png", img)
    assert PNG_COMPRESSION <= 3
    assert np.array_equal(read_image(tmp_path / "x.png"), img)


def _png_row_filters(data: bytes, row_bytes: int) -> set:
    """The filter type byte of every row of a non-interlaced PNG (2 = "up")."""
    import struct
    import zlib

    pos, idat = 8, b""
    while pos < len(data):
        n, kind = struct.unpack(">I4s", data[pos:pos + 8])
        if kind == b"IDAT":
            idat += data[pos + 8:pos + 8 + n]
        pos += 12 + n
    raw = zlib.decompress(idat)
    return {raw[i] for i in range(0, len(raw), row_bytes + 1)}


@pytest.mark.parametrize("shape,dtype", [((48, 40), np.uint8), ((48, 40, 3), np.uint8), ((48, 40, 4), np.uint8),
                                         ((48, 40, 3), np.uint16)])
def test_fast_pngs_filter_every_row_by_up_and_stay_lossless(tmp_path, shape, dtype):
    # libpng's adaptive filtering tries all five filters on every row; "up" alone encodes a 12 MP
    # photo in 0.44 s against 0.70 s, to a slightly smaller file (io.PNG_FAST_LEVEL).
    from homog_cli.io import SUITE_PNG_COMPRESSION, encode_image, read_image, write_image

    rng = np.random.default_rng(1)
    ramp = np.add.outer(np.arange(shape[0]), np.arange(shape[1])) * (3 if dtype == np.uint8 else 700)
    img = (ramp.reshape(shape[:2] + (1,) * (len(shape) - 2)) + rng.integers(0, 3, shape)).astype(dtype)
    row_bytes = shape[1] * (shape[2] if len(shape) == 3 else 1) * np.dtype(dtype).itemsize
    assert _png_row_filters(encode_image("x.png", img), row_bytes) == {2}
    assert _png_row_filters(encode_image("x.png", img, SUITE_PNG_COMPRESSION), row_bytes) != {2}
    write_image(tmp_path / "x.png", img)
    assert np.array_equal(read_image(tmp_path / "x.png"), img)
