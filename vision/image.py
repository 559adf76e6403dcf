"""Input images: validation and conversion to an 8-bit grayscale array (detector stage 0).

The detector accepts what a camera or an image file gives: ``(H, W)`` grayscale, ``(H, W, 3)`` BGR
or ``(H, W, 4)`` BGRA, as ``uint8`` (used as is), ``uint16`` (scaled by 1/257 to 8 bits) or a
floating type with values in ``[0, 1]`` (scaled by 255), in either byte order. Anything else is
an :class:`ImageError` whose message says what is wrong; :class:`vision.MarkerDetector` turns that into a not-detected
result, so a bad image never raises out of ``detect``.
"""
from __future__ import annotations

import cv2
import numpy as np

__all__ = ["ImageError", "MIN_SIZE_PX", "to_gray_u8"]

#: Smallest accepted image side, px (the 3 x 3 Sobel on every second row needs a few rows).
MIN_SIZE_PX = 16


class ImageError(ValueError):
    """The image cannot be processed; the message is the reason."""


def to_gray_u8(image: object) -> np.ndarray:
    """Validate ``image`` and return it as a C-contiguous ``(H, W)`` uint8 grayscale array.

    Colour images are taken as BGR(A) (OpenCV's order) and converted with ``cv2.cvtColor``.
    The caller's array is never modified.

    Raises:
        ImageError: not an array, empty, smaller than ``MIN_SIZE_PX`` on a side, wrong number of
            dimensions or channels, unsupported dtype, or non-finite / out-of-range float values.
    """
    if not isinstance(image, np.ndarray):
        raise ImageError(f"image must be a numpy array, got {type(image).__name__}")
    if image.size == 0:
        raise ImageError(f"image is empty (shape {image.shape})")
    if image.ndim not in (2, 3):
        raise ImageError(f"image must be (H, W) or (H, W, C), got shape {image.shape}")
    if image.ndim == 3 and image.shape[2] not in (1, 3, 4):
        raise ImageError(f"image must have 1, 3 or 4 channels, got {image.shape[2]}")
    h, w = image.shape[:2]
    if h < MIN_SIZE_PX or w < MIN_SIZE_PX:
        raise ImageError(f"image is {w} x {h} px; at least {MIN_SIZE_PX} x {MIN_SIZE_PX} needed")
    if not image.dtype.isnative:  # e.g. big-endian 16-bit samples read from a raw file
        image = image.astype(image.dtype.newbyteorder("="))
    if image.dtype == np.uint8:
        img = image
    elif image.dtype == np.uint16:
        img = (image.astype(np.uint32) * 255 // 65535).astype(np.uint8)
    elif np.issubdtype(image.dtype, np.floating):
        if not np.all(np.isfinite(image)):
            raise ImageError("image contains NaN or infinite values")
        lo, hi = float(image.min()), float(image.max())
        if lo < 0.0 or hi > 1.0:
            raise ImageError(f"a float image must hold values in [0, 1], got [{lo:g}, {hi:g}]")
        img = np.rint(image * 255.0).astype(np.uint8)
    else:
        raise ImageError(f"unsupported image dtype {image.dtype} (use uint8, uint16 or float)")
    if img.ndim == 3:
        if img.shape[2] == 1:
            img = img[:, :, 0]
        elif img.shape[2] == 3:
            img = cv2.cvtColor(np.ascontiguousarray(img), cv2.COLOR_BGR2GRAY)
        else:
            img = cv2.cvtColor(np.ascontiguousarray(img), cv2.COLOR_BGRA2GRAY)
    return np.ascontiguousarray(img)
