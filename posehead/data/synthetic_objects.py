"""The eight objects of the synthetic dataset: flat-coloured meshes in millimetres.

Boxes, cylinders, a cone, a wedge and an L-block; three of them symmetric (a can and a cone
with continuous symmetry, a brick with discrete symmetries).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["SYNTHETIC_OBJECTS", "SyntheticObject", "models_info_entry"]


_PALETTE = {
    "red": (200, 30, 35),
    "green": (40, 160, 60),
    "blue": (35, 70, 200),
    "yellow": (235, 200, 40),
    "white": (235, 235, 230),
    "black": (30, 30, 35),
    "orange": (240, 120, 20),
    "cyan": (40, 190, 200),
    "magenta": (190, 40, 160),
    "brown": (130, 80, 40),
    "gray": (130, 130, 135),
    "pink": (240, 150, 170),
}


def _box(size, colors, center=(0.0, 0.0, 0.0)):
    """Box of ``size`` (x, y, z) mm; ``colors`` for faces -x, +x, -y, +y, -z, +z."""
    sx, sy, sz = (s / 2 for s in size)
    v = np.array([[x, y, z] for x in (-sx, sx) for y in (-sy, sy) for z in (-sz, sz)]) + np.asarray(center)
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    faces, fc = [], []
    for q, c in zip(quads, colors):
        faces += [(q[0], q[1], q[2]), (q[0], q[2], q[3])]
        fc += [_PALETTE[c]] * 2
    return v, np.array(faces), np.array(fc, np.uint8)


def _frustum(r_bottom, r_top, height, side_colors, cap_colors, segments=16):
    """Cylinder/cone frustum about z, centred; ``side_colors(segment, band)`` gives colours of
    ``len(bands)`` horizontal bands, caps (bottom, top)."""
    bands = side_colors.shape[1]
    zs = np.linspace(-height / 2, height / 2, bands + 1)
    rs = np.linspace(r_bottom, r_top, bands + 1)
    ang = np.linspace(0, 2 * np.pi, segments, endpoint=False)
    ring = [np.stack([r * np.cos(ang), r * np.sin(ang), np.full(segments, z)], 1) for r, z in zip(rs, zs)]
    v = np.concatenate(ring + [np.array([[0, 0, zs[0]], [0, 0, zs[-1]]])])
    faces, fc = [], []
    for b in range(bands):
        for s in range(segments):
            a0, a1 = b * segments + s, b * segments + (s + 1) % segments
            b0, b1 = a0 + segments, a1 + segments
            faces += [(a0, a1, b1), (a0, b1, b0)]
            fc += [_PALETTE[side_colors[s, b]]] * 2
    c_bot, c_top = len(v) - 2, len(v) - 1
    top0 = bands * segments
    for s in range(segments):
        faces.append((c_bot, (s + 1) % segments, s))
        faces.append((c_top, top0 + s, top0 + (s + 1) % segments))
        fc += [_PALETTE[cap_colors[0]], _PALETTE[cap_colors[1]]]
    return v, np.array(faces), np.array(fc, np.uint8)


def _prism(width, depth, height, colors):
    """Right triangular prism (wedge): triangle in x-z extruded along y."""
    tri = np.array([[-width / 2, -height / 2], [width / 2, -height / 2], [-width / 2, height / 2]])
    v = np.array([[x, y, z] for y in (-depth / 2, depth / 2) for x, z in tri])
    faces = [(0, 2, 1), (3, 4, 5), (0, 1, 4), (0, 4, 3), (1, 2, 5), (1, 5, 4), (2, 0, 3), (2, 3, 5)]
    fcolors = [colors[0], colors[1], colors[2], colors[2], colors[3], colors[3], colors[4], colors[4]]
    return v, np.array(faces), np.array([_PALETTE[c] for c in fcolors], np.uint8)


def _merge(*parts):
    vs, fs, cs, off = [], [], [], 0
    for v, f, c in parts:
        vs.append(v)
        fs.append(f + off)
        cs.append(c)
        off += len(v)
    v = np.concatenate(vs)
    v -= (v.max(0) + v.min(0)) / 2  # centre the bounding box on the origin
    return v, np.concatenate(fs), np.concatenate(cs)


def _bands(segments, colors):
    return np.array([list(colors)] * segments, dtype=object)


def _striped(segments, colors, stripe_color, stripe=(0, 1, 2)):
    c = _bands(segments, colors)
    c[list(stripe), :] = stripe_color
    return c


@dataclass(frozen=True)
class SyntheticObject:
    name: str
    mesh: tuple  # (vertices (V,3) mm, faces (F,3), face colours (F,3) uint8)
    symmetries_discrete: tuple = ()  # (4,4) matrices, model frame, mm
    symmetries_continuous: tuple = ()  # ({"axis": [..], "offset": [..]},)


def _rot_diag(*d):
    m = np.eye(4)
    m[0, 0], m[1, 1], m[2, 2] = d
    return m


def _make_objects() -> tuple[SyntheticObject, ...]:
    seg = 16
    return (
        SyntheticObject("cereal_box", _box((60, 150, 200), ["red", "yellow", "blue", "green", "white", "black"])),
        SyntheticObject(
            "soup_can",
            _frustum(35, 35, 110, _bands(seg, ["gray", "red", "white", "red"]), ("gray", "white")),
            symmetries_continuous=({"axis": [0, 0, 1], "offset": [0, 0, 0]},),
        ),
        SyntheticObject(
            "mug",
            _merge(
                _frustum(40, 40, 95, _striped(seg, ["cyan", "cyan"], "magenta"), ("black", "cyan")),
                _box((30, 14, 60), ["magenta"] * 6, center=(52, 0, 0)),
            ),
        ),
        SyntheticObject(
            "brick",
            _box((45, 70, 100), ["orange", "orange", "brown", "brown", "pink", "pink"]),
            symmetries_discrete=tuple(_rot_diag(*d) for d in ((1, -1, -1), (-1, 1, -1), (-1, -1, 1))),
        ),
        SyntheticObject("wedge", _prism(120, 60, 80, ["green", "yellow", "blue", "red", "white"])),
        SyntheticObject(
            "drill",
            _merge(
                _box((150, 50, 50), ["yellow", "black", "yellow", "yellow", "gray", "yellow"], center=(25, 0, 60)),
                _box((45, 45, 130), ["black", "black", "blue", "black", "green", "black"], center=(0, 0, 0)),
            ),
        ),
        SyntheticObject(
            "bowl",
            _frustum(40, 75, 55, _bands(seg, ["blue", "white", "blue"]), ("black", "yellow")),
            symmetries_continuous=({"axis": [0, 0, 1], "offset": [0, 0, 0]},),
        ),
        SyntheticObject("flat_box", _box((140, 100, 35), ["cyan", "pink", "green", "orange", "magenta", "white"])),
    )


SYNTHETIC_OBJECTS = _make_objects()
"""The objects of the synthetic dataset, obj_id = index + 1."""


def models_info_entry(obj: SyntheticObject) -> dict:
    """The BOP ``models_info.json`` entry of ``obj`` (mm)."""
    v = obj.mesh[0]
    lo, hi = v.min(0), v.max(0)
    d = np.sqrt(((v[:, None] - v[None]) ** 2).sum(-1)).max()
    entry = {
        "diameter": float(d),
        "min_x": float(lo[0]),
        "min_y": float(lo[1]),
        "min_z": float(lo[2]),
        "size_x": float(hi[0] - lo[0]),
        "size_y": float(hi[1] - lo[1]),
        "size_z": float(hi[2] - lo[2]),
        "name": obj.name,
    }
    if obj.symmetries_discrete:
        entry["symmetries_discrete"] = [m.reshape(-1).tolist() for m in obj.symmetries_discrete]
    if obj.symmetries_continuous:
        entry["symmetries_continuous"] = [dict(s) for s in obj.symmetries_continuous]
    return entry
