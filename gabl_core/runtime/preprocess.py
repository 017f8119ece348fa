"""Camera images -> the model's input: decoding (raw ROS encodings, JPEG/PNG), centre crop, resize,
circular field-of-view mask. The one implementation, used by the ROS node (gabl_ros/conversions.py),
the evaluator and the simulator's FoV mask.
"""
from __future__ import annotations

import cv2
import numpy as np

from .. import camera
from ..camera import FOV_RADIUS
from ..errors import GablError

# ROS sensor_msgs/Image encodings we read: channels per pixel and the cv2 conversion to RGB.
RAW_ENCODINGS: dict[str, tuple[int, int | None]] = {
    "rgb8": (3, None),
    "bgr8": (3, cv2.COLOR_BGR2RGB),
    "mono8": (1, cv2.COLOR_GRAY2RGB),
    "rgba8": (4, cv2.COLOR_RGBA2RGB),
    "bgra8": (4, cv2.COLOR_BGRA2RGB),
}


class ImageError(GablError, ValueError):
    """An image cannot be decoded or used (bad encoding, short data, zero size, corrupt bytes)."""


def _size2(size: int | tuple[int, int]) -> tuple[int, int]:
    h, w = (size, size) if np.isscalar(size) else tuple(size)
    return int(h), int(w)


def fov_mask(size: int | tuple[int, int], radius: float = FOV_RADIUS) -> np.ndarray:
    """[H, W] bool: the bronchoscope's circular field of view (the simulator's mask, gabl_core.camera)."""
    return camera.fov_mask(*_size2(size), radius)


def prepare_image(img: np.ndarray, out_size: int | tuple[int, int], circle: bool = True) -> np.ndarray:
    """img: [H, W, 3] uint8 RGB, any size -> [out_h, out_w, 3] uint8 RGB.

    Centre-crops the largest square (the scope's image is a centred circle), resizes with INTER_AREA
    (anti-aliased downscaling) and, with `circle`, zeroes the pixels outside the circular field of
    view (fov_mask) exactly as the simulator renders them.
    """
    img = np.asarray(img)
    if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
        raise ImageError(f"expected an [H, W, 3] uint8 RGB image, got {img.dtype} {list(img.shape)}",
                         "decode it first with decode_raw / decode_compressed")
    h, w = img.shape[:2]
    if h == 0 or w == 0:
        raise ImageError(f"the image is empty ({w}x{h})", "send frames with a non-zero width and height")
    s = min(h, w)
    y0, x0 = (h - s) // 2, (w - s) // 2
    crop = img[y0:y0 + s, x0:x0 + s]
    oh, ow = _size2(out_size)
    # A copy where no resize is needed: never write into the caller's (possibly read-only) frame.
    out = crop.copy() if (s, s) == (oh, ow) else cv2.resize(crop, (ow, oh), interpolation=cv2.INTER_AREA)
    if circle:
        out[~fov_mask((oh, ow))] = 0
    return out


def decode_raw(data: bytes | memoryview | np.ndarray, height: int, width: int, encoding: str,
               step: int | None = None) -> np.ndarray:
    """A sensor_msgs/Image buffer -> [height, width, 3] uint8 RGB.

    data: at least height * step bytes (rows may be padded: step >= width * channels);
    encoding: one of RAW_ENCODINGS.
    """
    enc = str(encoding).strip().lower()
    if enc not in RAW_ENCODINGS:
        raise ImageError(f"unsupported image encoding '{encoding}'",
                         f"publish one of {', '.join(RAW_ENCODINGS)} or a jpeg/png CompressedImage")
    ch, code = RAW_ENCODINGS[enc]
    height, width = int(height), int(width)
    if height <= 0 or width <= 0:
        raise ImageError(f"the image is empty ({width}x{height})", "send frames with a non-zero width and height")
    step = width * ch if step is None or int(step) == 0 else int(step)
    if step < width * ch:
        raise ImageError(f"row step {step} is shorter than width x channels = {width * ch} for {enc}",
                         "set step to the row length in bytes (width x bytes per pixel, plus padding)")
    buf = np.frombuffer(data, dtype=np.uint8) if not isinstance(data, np.ndarray) else data.reshape(-1).view(np.uint8)
    if buf.size < height * step:
        raise ImageError(f"image data has {buf.size} bytes, shorter than height x step = {height} x {step}",
                         "send the whole frame (data must hold height * step bytes)")
    px = buf[:height * step].reshape(height, step)[:, :width * ch].reshape(height, width, ch)
    return np.ascontiguousarray(px) if code is None else cv2.cvtColor(np.ascontiguousarray(px), code)


EOI_SEARCH_BYTES = 64   # a JPEG's end-of-image marker is looked for in its last this many bytes


def decode_compressed(data: bytes | memoryview | np.ndarray, fmt: str = "") -> np.ndarray:
    """A sensor_msgs/CompressedImage payload (JPEG or PNG; fmt is its `format` field, for messages)
    -> [H, W, 3] uint8 RGB."""
    buf = np.frombuffer(data, dtype=np.uint8) if not isinstance(data, np.ndarray) else data.reshape(-1).view(np.uint8)
    if buf.size == 0:
        raise ImageError(f"compressed image ({fmt or 'no format'}) has no data", "send a whole JPEG or PNG frame")
    is_jpeg = buf.size >= 2 and buf[0] == 0xFF and buf[1] == 0xD8
    is_png = buf.size >= 8 and bytes(buf[:8]) == b"\x89PNG\r\n\x1a\n"
    if not (is_jpeg or is_png):
        raise ImageError(f"compressed image (format '{fmt}') is neither JPEG nor PNG",
                         "publish jpeg or png CompressedImage frames")
    if is_jpeg:
        # libjpeg decodes a truncated file with a grey bottom and only a warning; require the EOI marker
        # near the end (some cameras pad after it). FF D9 cannot occur inside entropy-coded data.
        tail = buf[-EOI_SEARCH_BYTES:]
        if not np.any((tail[:-1] == 0xFF) & (tail[1:] == 0xD9)):
            raise ImageError(f"JPEG data ({buf.size} bytes) is truncated or corrupt (no end-of-image marker)",
                             "send whole JPEG frames")
    img = cv2.imdecode(buf, cv2.IMREAD_COLOR)
    if img is None or img.size == 0:
        raise ImageError(f"{'JPEG' if is_jpeg else 'PNG'} data ({buf.size} bytes) is corrupt",
                         "send whole, valid frames")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def to_model_input(rgb: np.ndarray) -> np.ndarray:
    """rgb: [H, W, 3] uint8 -> [1, 3, H, W] float32 in [0, 1] (the frame_step `rgb` input)."""
    return np.ascontiguousarray(rgb.transpose(2, 0, 1)[None], dtype=np.float32) * np.float32(1.0 / 255.0)
