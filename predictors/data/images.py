"""Reading scene images and label maps at the image boundary (pixels), with clear errors."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
from PIL import Image

from predictors.data.errors import DataFormatError, DataNotFoundError


def image_size(path: Path) -> tuple[int, int]:
    """(height, width) from the file header, without decoding the pixels."""
    if path.is_dir():
        raise DataFormatError(path, "is a folder, not a file", expected="an image file")
    if not path.is_file():
        raise DataNotFoundError(f"image {path} does not exist")
    try:
        with Image.open(path) as img:
            width, height = img.size
    except OSError as exc:
        raise DataFormatError(path, f"not a readable image ({exc})") from None
    return int(height), int(width)


def read_image(path: Path) -> np.ndarray:
    """(H, W, 3) uint8 BGR image, as OpenCV draws on it."""
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise DataFormatError(path, "OpenCV could not decode this image")
    return img


def read_label_map(path: Path) -> np.ndarray:
    """(H, W) uint8 single-channel label image (e.g. a semantic mask)."""
    labels = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if labels is None:
        raise DataFormatError(path, "OpenCV could not decode this label image")
    if labels.ndim != 2:
        raise DataFormatError(
            path, f"{labels.shape[2]} channels", expected="a single-channel (grey) label map"
        )
    if labels.dtype != np.uint8:
        raise DataFormatError(path, f"pixel type {labels.dtype}", expected="8-bit labels")
    return labels
