"""Camera frames from the wire: header-first checks, bounded decoding, the training pipeline's resize.

A frame arrives as encoded bytes (PNG or JPEG) or as raw uint8 ``[h, w, 3]`` bytes with a
shape. ``probe_image`` reads only the image header (the PNG IHDR chunk / the JPEG SOF
segment: no pixel is decoded) and ``check_shape`` validates a raw shape, so the frame size is
checked against ``FrameLimits`` before any pixel buffer exists: a decompression bomb (an
11 KB PNG of 20000 x 20000 pixels) is refused at flat memory. ``decode_frame`` then decodes
into uint8 ``[h, w, 3]`` and ``resize_frame`` brings any size and aspect to the bundle's
``image_hw`` with the training pipeline's own resize (``rmjax.data.pipeline.resize_frames``),
so a served frame is exactly what the monitor saw in training.

Errors are ``FrameInputError(status, message)`` with ``status`` 400 (malformed) or 413 (too
large); the message names the camera and the field.
"""

from __future__ import annotations

import dataclasses
import io
import struct
import threading
from http import HTTPStatus

import numpy as np
import tensorflow as tf
from PIL import Image, UnidentifiedImageError

from rmjax.data.pipeline import resize_frames

FORMATS = ("PNG", "JPEG")
MAX_SIDE = 1 << 15           # no camera frame is wider or taller than this

_TF_LOCK = threading.Lock()  # one TF resize at a time: bounded CPU and memory under many sessions


class FrameInputError(ValueError):
    """A frame the service refuses: ``status`` 400 (malformed) or 413 (over a limit)."""

    def __init__(self, status: HTTPStatus, message: str):
        super().__init__(message)
        self.status = status


@dataclasses.dataclass(frozen=True)
class FrameLimits:
    """``max_pixels``: h * w of one decoded frame (default 4096 x 4096 = 16.8 M);
    ``max_encoded_bytes``: bytes of one encoded or raw frame."""

    max_pixels: int = 4096 * 4096
    max_encoded_bytes: int = 16 << 20


def _bad(camera: str, message: str, status: HTTPStatus = HTTPStatus.BAD_REQUEST) -> FrameInputError:
    return FrameInputError(status, f"camera {camera!r}: {message}")


def _check_size(camera: str, height: int, width: int, limits: FrameLimits, field: str) -> None:
    """``field``: where the size came from (``shape``, or the ``image`` header)."""
    if height < 1 or width < 1 or height > MAX_SIDE or width > MAX_SIDE:
        raise _bad(camera, f"field {field!r}: frame size {height}x{width}, each side must be in [1, {MAX_SIDE}]",
                   HTTPStatus.REQUEST_ENTITY_TOO_LARGE if max(height, width) > MAX_SIDE else HTTPStatus.BAD_REQUEST)
    if height * width > limits.max_pixels:
        raise _bad(camera, f"field {field!r}: frame of {height}x{width} = {height * width} pixels exceeds the limit "
                           f"of {limits.max_pixels} pixels per frame", HTTPStatus.REQUEST_ENTITY_TOO_LARGE)


def check_shape(camera: str, shape, limits: FrameLimits) -> tuple[int, int, int]:
    """A raw frame's ``shape`` (JSON list) -> ``(h, w, 3)``, checked before any buffer is made."""
    if not isinstance(shape, (list, tuple)) or len(shape) != 3 or \
            not all(isinstance(n, int) and not isinstance(n, bool) for n in shape):
        raise _bad(camera, f"field 'shape' must be [h, w, 3] (three integers), got {str(shape)[:80]}")
    height, width, channels = shape
    if channels != 3:
        raise _bad(camera, f"field 'shape' must end in 3 channels (RGB), got {channels}")
    _check_size(camera, height, width, limits, "shape")
    return height, width, 3


def _png_size(data: bytes) -> tuple[int, int] | None:
    """``(h, w)`` from a PNG's IHDR chunk (the first chunk after the signature)."""
    if len(data) >= 24 and data[:8] == b"\x89PNG\r\n\x1a\n" and data[12:16] == b"IHDR":
        width, height = struct.unpack(">II", data[16:24])
        return height, width
    return None


_JPEG_SOF = set(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}   # start-of-frame markers (not DHT/JPG/DAC)


def _jpeg_size(data: bytes) -> tuple[int, int] | None:
    """``(h, w)`` from a JPEG's first SOF segment (walking the marker segments, no decoding)."""
    if data[:2] != b"\xff\xd8":
        return None
    position = 2
    while position + 9 <= len(data):
        if data[position] != 0xFF:
            return None
        marker = data[position + 1]
        if marker == 0xFF:                      # fill byte
            position += 1
            continue
        if marker in (0x01, *range(0xD0, 0xD8)):  # stand-alone markers
            position += 2
            continue
        (length,) = struct.unpack(">H", data[position + 2:position + 4])
        if marker in _JPEG_SOF:
            height, width = struct.unpack(">HH", data[position + 5:position + 9])
            return height, width
        position += 2 + length
    return None


def probe_image(camera: str, data: bytes, limits: FrameLimits) -> tuple[int, int]:
    """``(h, w)`` of PNG/JPEG ``data`` from its header alone (PNG IHDR / JPEG SOF: nothing is
    decoded); checks the limits."""
    if len(data) > limits.max_encoded_bytes:
        raise _bad(camera, f"encoded frame of {len(data)} bytes exceeds {limits.max_encoded_bytes}",
                   HTTPStatus.REQUEST_ENTITY_TOO_LARGE)
    size = _png_size(data) or _jpeg_size(data)
    if size is None:
        raise _bad(camera, "field 'image': the bytes are not a PNG/JPEG image (no PNG IHDR or JPEG SOF header)")
    _check_size(camera, *size, limits, "image")
    return size


def decode_image(camera: str, data: bytes, limits: FrameLimits) -> np.ndarray:
    """PNG/JPEG bytes -> uint8 ``[h, w, 3]`` RGB, after ``probe_image``'s header checks."""
    height, width = probe_image(camera, data, limits)
    try:
        with Image.open(io.BytesIO(data)) as image:     # lazy open: the header again, then the pixels
            if image.format not in FORMATS or image.size != (width, height):
                raise _bad(camera, f"field 'image': Pillow reads a {image.format} of {image.size[1]}x{image.size[0]}, "
                                   f"the header says a {height}x{width} PNG/JPEG")
            decoded = np.asarray(image.convert("RGB"), np.uint8)
    except FrameInputError:
        raise
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError, Image.DecompressionBombError) as error:
        raise _bad(camera, f"field 'image': the bytes are not a valid PNG/JPEG image ({error})") from None
    if decoded.shape != (height, width, 3):
        raise _bad(camera, f"field 'image': decoded to {decoded.shape}, its header says {height}x{width}")
    return decoded


def decode_raw(camera: str, data: bytes, shape, limits: FrameLimits) -> np.ndarray:
    """Raw C-order uint8 bytes of ``shape`` [h, w, 3] -> the array (no copy)."""
    height, width, channels = check_shape(camera, shape, limits)
    if len(data) != height * width * channels:
        raise _bad(camera, f"field 'data': {len(data)} bytes do not fill shape {[height, width, channels]} of uint8 "
                           f"({height * width * channels} bytes)")
    return np.frombuffer(data, np.uint8).reshape(height, width, channels)


def resize_frame(frame: np.ndarray, image_hw: tuple[int, int]) -> np.ndarray:
    """uint8 ``[h, w, 3]`` of any size -> ``[*image_hw, 3]`` with the training pipeline's resize
    (returned unchanged when it already has that size)."""
    if tuple(frame.shape[:2]) == tuple(image_hw):
        return frame
    with _TF_LOCK:
        return resize_frames(tf.convert_to_tensor(frame[None]), tuple(image_hw))[0].numpy()
