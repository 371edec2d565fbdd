"""Point clouds as PLY files (binary little-endian, float32 x y z), readable by MeshLab and Open3D.

Only the subset of PLY we write is read back: one `vertex` element with float x, y, z first and
optionally uchar red, green, blue; other files raise RimrError naming the file and the problem.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from rimr.simulator.errors import RimrError
from rimr.simulator.files import write_bytes

_XYZ = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
_RGB = [("red", "u1"), ("green", "u1"), ("blue", "u1")]


def write_ply(path: str | Path, points: np.ndarray, colors: np.ndarray | None = None,
              comment: str | None = None) -> Path:
    """Write points [N, 3] (metres) and optional colors [N, 3] uint8 to a binary PLY, atomically."""
    path = Path(path)
    pts = np.asarray(points, dtype=np.float32)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise RimrError(f"{path}: points must be [N, 3], got shape {pts.shape}")
    fields = list(_XYZ)
    if colors is not None:
        colors = np.asarray(colors)
        if colors.shape != pts.shape:
            raise RimrError(f"{path}: colors shape {colors.shape} does not match points {pts.shape}")
        fields += _RGB
    rec = np.empty(len(pts), dtype=fields)
    rec["x"], rec["y"], rec["z"] = pts[:, 0], pts[:, 1], pts[:, 2]
    if colors is not None:
        rec["red"], rec["green"], rec["blue"] = (colors[:, i].astype(np.uint8) for i in range(3))
    header = ["ply", "format binary_little_endian 1.0"]
    if comment:
        header += [f"comment {line}" for line in comment.splitlines()]
    header += [f"element vertex {len(pts)}"]
    header += [f"property float {n}" for n, _ in _XYZ]
    if colors is not None:
        header += [f"property uchar {n}" for n, _ in _RGB]
    header += ["end_header"]
    return write_bytes(path, ("\n".join(header) + "\n").encode("ascii") + rec.tobytes())


_TYPES = {"float": "<f4", "float32": "<f4", "double": "<f8", "float64": "<f8",
          "uchar": "u1", "uint8": "u1", "int": "<i4", "int32": "<i4", "uint": "<u4", "uint32": "<u4",
          "short": "<i2", "int16": "<i2", "ushort": "<u2", "uint16": "<u2", "char": "i1", "int8": "i1"}


def read_ply(path: str | Path) -> tuple[np.ndarray, np.ndarray | None]:
    """Read a binary little-endian PLY with one vertex element -> (points [N, 3] float32, colors [N, 3] | None)."""
    path = Path(path)
    with open(path, "rb") as f:
        if f.readline().strip() != b"ply":
            raise RimrError(f"{path}: not a PLY file (no 'ply' magic)")
        fields, count, fmt, element = [], None, None, None
        while True:
            line = f.readline()
            if not line:
                raise RimrError(f"{path}: PLY header has no end_header")
            words = line.decode("ascii", "replace").split()
            if not words or words[0] in ("comment", "obj_info"):
                continue
            if words[0] == "format":
                fmt = words[1]
            elif words[0] == "element":
                element = words[1]
                if element == "vertex":
                    count = int(words[2])
                elif count is not None:
                    raise RimrError(f"{path}: only a vertex element is supported, found '{element}'")
            elif words[0] == "property" and element == "vertex":
                if words[1] == "list" or words[1] not in _TYPES:
                    raise RimrError(f"{path}: unsupported vertex property '{' '.join(words[1:])}'")
                fields.append((words[2], _TYPES[words[1]]))
            elif words[0] == "end_header":
                break
        if fmt != "binary_little_endian":
            raise RimrError(f"{path}: format '{fmt}' is not supported (binary_little_endian only)")
        names = [n for n, _ in fields]
        if count is None or names[:3] != ["x", "y", "z"]:
            raise RimrError(f"{path}: needs a vertex element with x, y, z first, got {names}")
        dtype = np.dtype(fields)
        data = f.read(dtype.itemsize * count)
    if len(data) != dtype.itemsize * count:
        raise RimrError(f"{path}: truncated, {len(data)} bytes of vertex data for {count} vertices")
    rec = np.frombuffer(data, dtype=dtype, count=count)
    pts = np.stack([rec["x"], rec["y"], rec["z"]], axis=1).astype(np.float32)
    colors = None
    if all(n in names for n in ("red", "green", "blue")):
        colors = np.stack([rec["red"], rec["green"], rec["blue"]], axis=1).astype(np.uint8)
    return pts, colors
