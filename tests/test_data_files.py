"""PLY and PNG files: the writers, the readers, and every PNG filter type."""

from __future__ import annotations

import struct
import zlib

import numpy as np
import pytest

from posehead.data import PlyMesh, read_ply, read_png, sample_surface_points, write_ply, write_png


def test_ply_binary_round_trip_and_ascii_read(tmp_path):
    rng = np.random.default_rng(0)
    v = rng.normal(size=(10, 3)) * 50
    f = rng.integers(0, 10, size=(7, 3))
    c = rng.integers(0, 256, size=(7, 3)).astype(np.uint8)
    write_ply(tmp_path / "m.ply", PlyMesh(v, f, c))
    m = read_ply(tmp_path / "m.ply")
    np.testing.assert_allclose(m.vertices, v, rtol=1e-6, atol=1e-4)
    np.testing.assert_array_equal(m.faces, f)
    np.testing.assert_array_equal(m.face_colors, c)
    ascii_ply = (
        "ply\nformat ascii 1.0\ncomment quad\nelement vertex 4\nproperty float x\nproperty float y\n"
        "property float z\nproperty uchar red\nproperty uchar green\nproperty uchar blue\nelement face 1\n"
        "property list uchar int vertex_indices\nend_header\n"
        "0 0 0 1 2 3\n1 0 0 1 2 3\n1 1 0 1 2 3\n0 1 0 1 2 3\n4 0 1 2 3\n"
    )
    (tmp_path / "a.ply").write_text(ascii_ply)
    m = read_ply(tmp_path / "a.ply")
    assert m.vertices.shape == (4, 3) and m.faces.tolist() == [[0, 1, 2], [0, 2, 3]]  # quad fanned
    pts = sample_surface_points(m, 200, seed=1)
    assert pts.shape == (200, 3) and (pts[:, 2] == 0).all() and (pts[:, :2] >= 0).all() and (pts[:, :2] <= 1).all()
    (tmp_path / "bad.ply").write_text("ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nend_header\n0 1\n")
    with pytest.raises(ValueError, match=r"bad\.ply: vertex element has no property 'y'"):
        read_ply(tmp_path / "bad.ply")


def test_png_round_trip_and_filtered_pngs(tmp_path):
    rng = np.random.default_rng(0)
    img = rng.integers(0, 256, size=(13, 17, 3), dtype=np.uint8)
    write_png(tmp_path / "a.png", img)
    np.testing.assert_array_equal(read_png(tmp_path / "a.png"), img)
    PIL = pytest.importorskip("PIL.Image")
    np.testing.assert_array_equal(np.asarray(PIL.open(tmp_path / "a.png")), img)
    # Smooth content makes Pillow's encoder use the Sub/Up/Average/Paeth filters.
    yy, xx = np.mgrid[0:20, 0:24]
    smooth = np.stack([xx * 9, yy * 11, (xx + yy) * 5], -1).astype(np.uint8) + rng.integers(
        0, 3, (20, 24, 3), dtype=np.uint8
    )
    for mode, arr in (("RGB", smooth), ("L", smooth[..., 0]), ("RGBA", np.dstack([smooth, smooth[..., :1]]))):
        PIL.fromarray(arr, mode).save(tmp_path / f"{mode}.png")
        expect = np.asarray(PIL.open(tmp_path / f"{mode}.png").convert("RGB"))
        np.testing.assert_array_equal(read_png(tmp_path / f"{mode}.png"), expect)


def _png_with_filter(path, img: np.ndarray, ftype: int) -> None:
    """An RGB PNG whose every row uses filter ``ftype`` (0-4), encoded here by the spec."""
    h, w, _ = img.shape
    raw, prev = b"", np.zeros(w * 3, np.int32)
    for y in range(h):
        cur = img[y].reshape(-1).astype(np.int32)
        out = np.zeros_like(cur)
        for x in range(w * 3):
            a = cur[x - 3] if x >= 3 else 0
            b, c = prev[x], (prev[x - 3] if x >= 3 else 0)
            p = a + b - c
            paeth = (
                a if abs(p - a) <= abs(p - b) and abs(p - a) <= abs(p - c) else (b if abs(p - b) <= abs(p - c) else c)
            )
            pred = (0, a, b, (a + b) // 2, paeth)[ftype]
            out[x] = (cur[x] - pred) & 0xFF
        raw += bytes([ftype]) + out.astype(np.uint8).tobytes()
        prev = cur

    def chunk(kind, data):
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    with open(path, "wb") as f:
        f.write(
            b"\x89PNG\r\n\x1a\n"
            + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0))
            + chunk(b"IDAT", zlib.compress(raw))
            + chunk(b"IEND", b"")
        )


@pytest.mark.parametrize("ftype", [0, 1, 2, 3, 4])
def test_png_reader_undoes_every_filter_type(tmp_path, ftype):
    img = np.random.default_rng(ftype).integers(0, 256, size=(6, 7, 3), dtype=np.uint8)
    _png_with_filter(tmp_path / "f.png", img, ftype)
    np.testing.assert_array_equal(read_png(tmp_path / "f.png"), img)
