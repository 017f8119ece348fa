"""Image decoding (the node's one implementation) and model-input preparation, with their errors."""
import cv2
import numpy as np
import pytest

from gabl_core.errors import GablError
from gabl_core.runtime.preprocess import (ImageError, decode_compressed, decode_raw, fov_mask, prepare_image,
                                          to_model_input)

RNG = np.random.default_rng(0)
IMG = RNG.integers(0, 256, (6, 5, 3), dtype=np.uint8)   # RGB, H=6, W=5


def padded(px: np.ndarray, pad: int) -> tuple[bytes, int]:
    rows = px.reshape(px.shape[0], -1)
    step = rows.shape[1] + pad
    return np.concatenate([rows, np.full((rows.shape[0], pad), 77, np.uint8)], 1).tobytes(), step


@pytest.mark.parametrize("enc,px", [
    ("rgb8", IMG), ("bgr8", IMG[..., ::-1]),
    ("rgba8", np.concatenate([IMG, np.full((6, 5, 1), 9, np.uint8)], -1)),
    ("bgra8", np.concatenate([IMG[..., ::-1], np.full((6, 5, 1), 9, np.uint8)], -1)),
])
@pytest.mark.parametrize("pad", [0, 3])
def test_decode_raw_colour_encodings_with_row_padding(enc, px, pad):
    data, step = padded(np.ascontiguousarray(px), pad)
    assert np.array_equal(decode_raw(data, 6, 5, enc, step), IMG)


def test_decode_raw_mono_replicates():
    g = IMG[..., 0]
    data, step = padded(g[..., None], 1)
    out = decode_raw(data, 6, 5, "mono8", step)
    assert out.shape == (6, 5, 3) and np.array_equal(out[..., 2], g) and np.array_equal(out[..., 0], g)


@pytest.mark.parametrize("args,match", [
    ((IMG.tobytes(), 6, 5, "yuv422"), "unsupported image encoding 'yuv422'"),
    ((IMG.tobytes()[:-1], 6, 5, "rgb8", 15), "shorter than height x step"),
    ((b"", 0, 5, "rgb8", 15), "empty"),
    ((IMG.tobytes(), 6, 5, "rgb8", 10), "row step 10 is shorter"),
])
def test_decode_raw_errors_name_the_problem(args, match):
    with pytest.raises(ImageError, match=match) as e:
        decode_raw(*args)
    assert isinstance(e.value, ValueError) and isinstance(e.value, GablError) and "Fix:" in str(e.value)


def test_decode_compressed_png_exact_and_jpeg_close():
    img = RNG.integers(0, 256, (40, 30, 3), dtype=np.uint8)
    img[:] = cv2.GaussianBlur(img, (9, 9), 3)
    png = cv2.imencode(".png", img[..., ::-1])[1].tobytes()
    assert np.array_equal(decode_compressed(png, "png"), img)
    jpg = cv2.imencode(".jpg", img[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, 95])[1].tobytes()
    out = decode_compressed(jpg, "jpeg")
    assert out.shape == img.shape and np.abs(out.astype(int) - img).mean() < 4
    # bytes after the end-of-image marker (some cameras pad) are not a truncated frame
    for pad in (b"\x00" * 7, b"\x12\x34" * 8, b"\xff" * 3):
        assert np.array_equal(decode_compressed(jpg + pad, "jpeg"), out)


@pytest.mark.parametrize("mangle,match", [
    (lambda j: j[: len(j) // 2], "truncated or corrupt"),
    (lambda j: j[:-2] + b"\x00" * 8, "truncated or corrupt"),   # the marker alone missing
    (lambda j: b"", "has no data"),
    (lambda j: b"GIF89a" + j[6:], "neither JPEG nor PNG"),
    (lambda j: j[:2] + b"\x00" * 100 + b"\xff\xd9", "corrupt"),
])
def test_decode_compressed_errors(mangle, match):
    jpg = cv2.imencode(".jpg", np.zeros((16, 16, 3), np.uint8))[1].tobytes()
    with pytest.raises(ImageError, match=match):
        decode_compressed(mangle(jpg), "jpeg")


def test_prepare_image_crops_centre_square_resizes_and_masks():
    img = np.zeros((720, 1280, 3), np.uint8)
    img[:, 280:1000] = 200                      # the centre 720x720 square is bright, the sides black
    out = prepare_image(img, 64)
    assert out.shape == (64, 64, 3) and out.dtype == np.uint8
    mask = fov_mask(64)
    assert np.all(out[mask] == 200) and np.all(out[~mask] == 0)
    assert prepare_image(img, (64, 64), circle=False).min() == 200
    assert mask[32, 32] and mask[32, 1] and not mask[32, 0] and not mask[0, 0]
    assert mask.sum() == pytest.approx(np.pi * (0.98 * 32) ** 2, rel=0.02)
    assert fov_mask(64, radius=1.0)[32, 0]


def test_prepare_image_refuses_wrong_input():
    with pytest.raises(ImageError, match="uint8 RGB"):
        prepare_image(np.zeros((8, 8), np.uint8), 4)
    with pytest.raises(ImageError, match="empty"):
        prepare_image(np.zeros((0, 8, 3), np.uint8), 4)


def test_to_model_input_layout():
    x = to_model_input(IMG)
    assert x.shape == (1, 3, 6, 5) and x.dtype == np.float32
    assert x[0, 1, 2, 3] == pytest.approx(IMG[2, 3, 1] / 255.0)


def test_prepare_image_at_model_size_leaves_input_untouched():
    """A frame already at the model size (a read-only memory map in the evaluator) is copied, not masked in place."""
    img = np.full((64, 64, 3), 200, np.uint8)
    img.setflags(write=False)
    out = prepare_image(img, 64)
    assert out[0, 0].tolist() == [0, 0, 0] and out[32, 32].tolist() == [200, 200, 200]
    assert img[0, 0].tolist() == [200, 200, 200]
