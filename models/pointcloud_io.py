"""Point clouds as PLY files (binary little-endian, float32 x y z), readable by MeshLab and Open3D.

`write_ply` writes one `vertex` element (float x, y, z, optionally uchar red, green, blue);
`read_ply` reads the vertices of any PLY file through trimesh.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
import trimesh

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


def read_ply(path: str | Path) -> tuple[np.ndarray, np.ndarray | None]:
    """The vertices of a PLY file -> (points [N, 3] float32, colors [N, 3] uint8 or None).

    Read with trimesh, so ASCII and binary files, any vertex property types and meshes (faces are
    ignored) are accepted; a file that is not a readable PLY is a RimrError naming it."""
    path = Path(path)
    if not path.is_file():
        raise RimrError(f"{path}: PLY file not found")
    try:
        geometry = trimesh.load(path, file_type="ply", process=False)
    except Exception as exc:  # trimesh raises ValueError, KeyError, IndexError ... for damaged files
        raise RimrError(f"{path}: not a readable PLY file ({type(exc).__name__}: {exc})") from None
    if isinstance(geometry, trimesh.Scene):  # what trimesh returns for a file without vertices
        if not geometry.is_empty:
            raise RimrError(f"{path}: holds several geometries; expected one point cloud or mesh")
        return np.zeros((0, 3), np.float32), None
    points = np.asarray(geometry.vertices, np.float32)
    colors = None
    if isinstance(geometry, trimesh.PointCloud):
        if len(geometry.colors):
            colors = np.asarray(geometry.colors)[:, :3].astype(np.uint8)
    elif geometry.visual.kind == "vertex":
        colors = np.asarray(geometry.visual.vertex_colors)[:, :3].astype(np.uint8)
    return points, colors
