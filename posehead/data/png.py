"""Image files: PNG read/write without dependencies, Pillow for everything else when present.

The synthetic generator writes 8-bit RGB PNGs with zlib alone, and the reader here decodes
any non-interlaced 8-bit PNG (gray, gray+alpha, RGB, RGBA, palette), so the embedded
default dataset needs nothing beyond numpy. Real datasets (YCB-V ships JPEG/PNG, some 16-bit)
are read with Pillow when it is installed.
"""

from __future__ import annotations

import os
import struct
import zlib
from types import ModuleType

import numpy as np

__all__ = ["ImageReadError", "read_image", "read_png", "write_png"]

_SIGNATURE = b"\x89PNG\r\n\x1a\n"

_PILImage: ModuleType | None
try:  # Pillow is optional: used for JPEG and exotic PNGs.
    from PIL import Image as _PILImage
except ImportError:  # pragma: no cover - depends on the environment
    _PILImage = None


class ImageReadError(ValueError):
    """An image file that cannot be decoded; the message names the file."""


def _chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)


def write_png(path: str | os.PathLike, rgb: np.ndarray, compress_level: int = 6) -> None:
    """Write ``rgb`` (H, W, 3) uint8 as an 8-bit RGB PNG (filter 'none' on every row)."""
    rgb = np.asarray(rgb)
    if rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"write_png needs an (H, W, 3) uint8 array, got {rgb.dtype} {rgb.shape}")
    h, w, _ = rgb.shape
    raw = np.concatenate([np.zeros((h, 1), np.uint8), rgb.reshape(h, w * 3)], axis=1)
    ihdr = struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0)
    with open(path, "wb") as f:
        f.write(
            _SIGNATURE
            + _chunk(b"IHDR", ihdr)
            + _chunk(b"IDAT", zlib.compress(raw.tobytes(), compress_level))
            + _chunk(b"IEND", b"")
        )


def _unfilter(data: np.ndarray, h: int, stride: int, bpp: int, path: str) -> np.ndarray:
    rows = data.reshape(h, stride + 1)
    out = np.zeros((h, stride), np.uint8)
    prev = np.zeros(stride, np.int32)
    for y in range(h):
        ftype, line = rows[y, 0], rows[y, 1:].astype(np.int32)
        if ftype == 0:
            cur = line
        elif ftype == 1:  # Sub: running sum per channel
            cur = np.cumsum(line.reshape(-1, bpp), axis=0).reshape(-1) & 0xFF
        elif ftype == 2:  # Up
            cur = (line + prev) & 0xFF
        elif ftype in (3, 4):  # Average, Paeth: sequential along the row
            cur = line.copy()
            for x in range(stride):
                a = cur[x - bpp] if x >= bpp else 0
                b = prev[x]
                if ftype == 3:
                    pred = (a + b) >> 1
                else:
                    c = prev[x - bpp] if x >= bpp else 0
                    p = a + b - c
                    pa, pb, pc = abs(p - a), abs(p - b), abs(p - c)
                    pred = a if (pa <= pb and pa <= pc) else (b if pb <= pc else c)
                cur[x] = (cur[x] + pred) & 0xFF
        else:
            raise ImageReadError(f"{path}: PNG row {y} has unknown filter type {ftype}")
        out[y] = cur
        prev = cur
    return out


def read_png(path: str | os.PathLike) -> np.ndarray:
    """Decode a non-interlaced 8-bit PNG to (H, W, 3) uint8 RGB (alpha dropped, gray repeated)."""
    path = os.fspath(path)
    with open(path, "rb") as f:
        blob = f.read()
    if not blob.startswith(_SIGNATURE):
        raise ImageReadError(f"{path}: not a PNG file (bad signature)")
    pos, idat, palette, header = 8, [], None, None
    while pos + 8 <= len(blob):
        (length,), kind = struct.unpack(">I", blob[pos : pos + 4]), blob[pos + 4 : pos + 8]
        data = blob[pos + 8 : pos + 8 + length]
        if len(data) != length:
            raise ImageReadError(f"{path}: PNG chunk {kind!r} truncated")
        pos += 12 + length
        if kind == b"IHDR":
            header = struct.unpack(">IIBBBBB", data)
        elif kind == b"PLTE":
            palette = np.frombuffer(data, np.uint8).reshape(-1, 3)
        elif kind == b"IDAT":
            idat.append(data)
        elif kind == b"IEND":
            break
    if header is None or not idat:
        raise ImageReadError(f"{path}: PNG has no IHDR or no IDAT chunk (file truncated?)")
    w, h, depth, color, _, _, interlace = header
    channels = {0: 1, 2: 3, 3: 1, 4: 2, 6: 4}.get(color)
    if depth != 8 or interlace != 0 or channels is None:
        raise ImageReadError(
            f"{path}: PNG with bit depth {depth}, colour type {color}, interlace {interlace} needs Pillow "
            "(pip install pillow); the built-in reader handles 8-bit non-interlaced PNGs only"
        )
    try:
        pixels = np.frombuffer(zlib.decompress(b"".join(idat)), np.uint8)
    except zlib.error as e:
        raise ImageReadError(f"{path}: PNG image data is corrupt ({e})") from None
    stride = w * channels
    if pixels.size != h * (stride + 1):
        raise ImageReadError(f"{path}: PNG image data has {pixels.size} bytes, expected {h * (stride + 1)}")
    px = _unfilter(pixels, h, stride, channels, path).reshape(h, w, channels)
    if color == 3:
        if palette is None:
            raise ImageReadError(f"{path}: palette PNG without a PLTE chunk")
        return palette[px[..., 0]]
    if channels in (1, 2):
        return np.repeat(px[..., :1], 3, axis=2)
    return np.ascontiguousarray(px[..., :3])


def read_image(path: str | os.PathLike) -> np.ndarray:
    """Any image as (H, W, 3) uint8 RGB: Pillow when installed, else the built-in PNG reader."""
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise ImageReadError(f"{path}: image file missing")
    if _PILImage is not None:
        try:
            with _PILImage.open(path) as im:
                if im.mode in ("I;16", "I;16B", "I"):  # 16-bit gray: scale to 8 bit
                    arr = np.asarray(im, np.float64)
                    arr = (arr / max(arr.max(), 1.0) * 255.0).astype(np.uint8)
                    return np.repeat(arr[..., None], 3, axis=2)
                return np.asarray(im.convert("RGB"))
        except (OSError, SyntaxError, ValueError) as e:
            raise ImageReadError(f"{path}: cannot decode image ({e})") from None
    if path.lower().endswith(".png"):
        return read_png(path)
    raise ImageReadError(f"{path}: reading {os.path.splitext(path)[1]} images needs Pillow (pip install pillow)")
