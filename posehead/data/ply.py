"""PLY meshes: read the BOP object models (ascii or binary), write ours, sample surface points.

BOP models are triangle meshes in millimetres with per-vertex (and sometimes per-face)
colours. Only what the pose metrics need is read: vertex positions and triangle faces.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = ["PlyFormatError", "PlyMesh", "read_ply", "write_ply", "sample_surface_points"]


class PlyFormatError(ValueError):
    """A .ply file that cannot be read; the message names the file and what is wrong."""


_PLY_TYPES = {
    "char": "i1",
    "int8": "i1",
    "uchar": "u1",
    "uint8": "u1",
    "short": "i2",
    "int16": "i2",
    "ushort": "u2",
    "uint16": "u2",
    "int": "i4",
    "int32": "i4",
    "uint": "u4",
    "uint32": "u4",
    "float": "f4",
    "float32": "f4",
    "double": "f8",
    "float64": "f8",
}


@dataclass
class PlyMesh:
    """``vertices`` (V, 3) float64 in the file's units (mm for BOP); ``faces`` (F, 3) int64
    vertex indices (polygons are fanned into triangles); ``face_colors`` (F, 3) uint8 or None."""

    vertices: np.ndarray
    faces: np.ndarray
    face_colors: np.ndarray | None = None


@dataclass
class _Element:
    name: str
    count: int
    properties: list  # (name, dtype) or (name, count_dtype, item_dtype) for lists


def _parse_header(path: str, f) -> tuple[str, list[_Element]]:
    if f.readline().strip() != b"ply":
        raise PlyFormatError(f"{path}: not a PLY file (first line must be 'ply')")
    fmt, elements = None, []
    while True:
        raw = f.readline()
        if not raw:
            raise PlyFormatError(f"{path}: header has no 'end_header' line")
        words = raw.decode("ascii", errors="replace").split()
        if not words or words[0] in ("comment", "obj_info"):
            continue
        if words[0] == "end_header":
            break
        if words[0] == "format":
            fmt = words[1] if len(words) > 1 else ""
            if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
                raise PlyFormatError(f"{path}: unsupported format {fmt!r}")
        elif words[0] == "element":
            try:
                elements.append(_Element(words[1], int(words[2]), []))
            except (IndexError, ValueError):
                raise PlyFormatError(f"{path}: bad element line {raw!r}") from None
        elif words[0] == "property":
            if not elements:
                raise PlyFormatError(f"{path}: property before any element")
            prop: tuple[str, ...]
            try:
                if words[1] == "list":
                    prop = (words[4], _PLY_TYPES[words[2]], _PLY_TYPES[words[3]])
                else:
                    prop = (words[2], _PLY_TYPES[words[1]])
            except (IndexError, KeyError):
                raise PlyFormatError(f"{path}: bad property line {raw!r}") from None
            elements[-1].properties.append(prop)
    if fmt is None:
        raise PlyFormatError(f"{path}: header has no 'format' line")
    return fmt, elements


def _fan(polygons: list[np.ndarray]) -> np.ndarray:
    tris = [np.stack([p[[0, i, i + 1]] for i in range(1, len(p) - 1)]) for p in polygons if len(p) >= 3]
    return np.concatenate(tris).astype(np.int64) if tris else np.zeros((0, 3), np.int64)


def read_ply(path: str | os.PathLike) -> PlyMesh:
    """Vertices and triangles of a PLY mesh (ascii, binary little- or big-endian)."""
    path = os.fspath(path)
    try:
        f = open(path, "rb")
    except OSError as e:
        raise PlyFormatError(f"{path}: cannot open model file ({e.strerror})") from None
    with f:
        fmt, elements = _parse_header(path, f)
        body = f.read()
    vertices = faces = face_colors = None
    endian = "<" if fmt == "binary_little_endian" else ">"
    tokens, pos = (body.split() if fmt == "ascii" else None), 0
    for el in elements:
        has_list = any(len(p) == 3 for p in el.properties)
        cols: dict[str, Any]  # property name -> column array, or a list of values when the element has a list
        if fmt == "ascii":
            assert tokens is not None  # split above for an ascii body
            if not has_list:
                n = len(el.properties) * el.count
                if pos + n > len(tokens):
                    raise PlyFormatError(f"{path}: element {el.name!r} truncated")
                table = np.array(tokens[pos : pos + n], dtype=np.float64).reshape(el.count, -1)
                pos += n
                cols = {p[0]: table[:, i] for i, p in enumerate(el.properties)}
            else:
                cols = {p[0]: [] for p in el.properties}
                for _ in range(el.count):
                    for p in el.properties:
                        if len(p) == 3:
                            k = int(tokens[pos])
                            pos += 1
                            cols[p[0]].append(np.array(tokens[pos : pos + k], dtype=np.int64))
                            pos += k
                        else:
                            cols[p[0]].append(float(tokens[pos]))
                            pos += 1
        else:
            if not has_list:
                dt = np.dtype([(p[0], endian + p[1]) for p in el.properties])
                n = dt.itemsize * el.count
                if pos + n > len(body):
                    raise PlyFormatError(f"{path}: element {el.name!r} truncated")
                arr = np.frombuffer(body, dt, el.count, pos)
                pos += n
                assert dt.names is not None  # a structured dtype always has field names
                cols = {name: arr[name] for name in dt.names}
            else:
                cols = {p[0]: [] for p in el.properties}
                for _ in range(el.count):
                    for p in el.properties:
                        if len(p) == 3:
                            cdt, idt = np.dtype(endian + p[1]), np.dtype(endian + p[2])
                            k = int(np.frombuffer(body, cdt, 1, pos)[0])
                            pos += cdt.itemsize
                            cols[p[0]].append(np.frombuffer(body, idt, k, pos).astype(np.int64))
                            pos += idt.itemsize * k
                        else:
                            dt1 = np.dtype(endian + p[1])
                            cols[p[0]].append(np.frombuffer(body, dt1, 1, pos)[0])
                            pos += dt1.itemsize
        if el.name == "vertex":
            try:
                vertices = np.stack([np.asarray(cols[c], np.float64) for c in ("x", "y", "z")], 1)
            except KeyError as e:
                raise PlyFormatError(f"{path}: vertex element has no property {e.args[0]!r}") from None
        elif el.name == "face":
            key = "vertex_indices" if "vertex_indices" in cols else "vertex_index"
            if key not in cols:
                raise PlyFormatError(f"{path}: face element has no 'vertex_indices' list")
            polys = cols[key]
            faces = _fan(polys)
            if all(c in cols for c in ("red", "green", "blue")) and all(len(p) == 3 for p in polys):
                face_colors = np.stack([np.asarray(cols[c]) for c in ("red", "green", "blue")], 1).astype(np.uint8)
    if vertices is None:
        raise PlyFormatError(f"{path}: no 'vertex' element")
    if faces is None:
        faces = np.zeros((0, 3), np.int64)
    if len(faces) and (faces.min() < 0 or faces.max() >= len(vertices)):
        raise PlyFormatError(f"{path}: face indices outside 0..{len(vertices) - 1}")
    return PlyMesh(vertices, faces, face_colors)


def write_ply(path: str | os.PathLike, mesh: PlyMesh) -> None:
    """Binary little-endian PLY with float vertices, triangle faces and optional face colours."""
    v = np.ascontiguousarray(mesh.vertices, "<f4")
    faces = np.asarray(mesh.faces, np.int64)
    header = [
        "ply",
        "format binary_little_endian 1.0",
        "comment written by posehead",
        f"element vertex {len(v)}",
        "property float x",
        "property float y",
        "property float z",
        f"element face {len(faces)}",
        "property list uchar int vertex_indices",
    ]
    fields = [("n", "u1"), ("idx", "<i4", (3,))]
    if mesh.face_colors is not None:
        header += ["property uchar red", "property uchar green", "property uchar blue"]
        fields.append(("rgb", "u1", (3,)))
    header.append("end_header")
    table = np.zeros(len(faces), np.dtype(fields))
    table["n"] = 3
    table["idx"] = faces
    if mesh.face_colors is not None:
        table["rgb"] = mesh.face_colors
    with open(path, "wb") as f:
        f.write(("\n".join(header) + "\n").encode("ascii"))
        f.write(v.tobytes())
        f.write(table.tobytes())


def sample_surface_points(mesh: PlyMesh, n: int, seed: int = 0) -> np.ndarray:
    """``n`` points (n, 3) spread over the mesh surface, area-weighted and deterministic for
    ``seed``. Meshes with at least ``n`` vertices and no faces give a vertex subset instead."""
    rng = np.random.default_rng(seed)
    v, f = mesh.vertices, mesh.faces
    if len(f) == 0:
        if len(v) == 0:
            raise ValueError("cannot sample points from a mesh with no vertices")
        return v[rng.choice(len(v), n, replace=len(v) < n)]
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    if area.sum() <= 0:
        raise ValueError("cannot sample points from a mesh whose faces all have zero area")
    tri = rng.choice(len(f), n, p=area / area.sum())
    r1, r2 = rng.random(n), rng.random(n)
    s = np.sqrt(r1)  # uniform over the triangle
    return (1 - s)[:, None] * a[tri] + (s * (1 - r2))[:, None] * b[tri] + (s * r2)[:, None] * c[tri]
