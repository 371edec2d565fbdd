"""Mesh building blocks for procedural assets: rounded polylines, lofts, sheets, solids of revolution.

Pure functions of numpy arrays; every mesh comes back closed and outward-facing where the docstring
says so, with a vertex order fixed by the inputs (so the same inputs give the same bytes).
"""
from __future__ import annotations

from functools import lru_cache

import numpy as np
import trimesh


@lru_cache(maxsize=64)
def _unit_steps(n: int, ends: bool) -> np.ndarray:
    """[n, 1] evenly spaced parameters in [0, 1] (with or without the end points), read-only."""
    t = np.linspace(0, 1, n)[:, None] if ends else np.linspace(0, 1, n + 2)[1:-1, None]
    t.flags.writeable = False
    return t


def fillet_polyline(ctrl: np.ndarray, radii: np.ndarray, corner_pts: np.ndarray, line_pts: np.ndarray,
                    scale: int = 1) -> np.ndarray:
    """Sample a polyline whose corners are rounded by quadratic Bezier fillets.

    ctrl [K, 2] control points; radii [K] tangent length at each corner (ends ignored; clamped to 45 %
    of the adjacent pieces, so neighbouring fillets never overlap); corner_pts [K] points per corner
    (both tangent points included, >= 2); line_pts [K - 1] interior points per straight piece.
    `scale` > 1 refines the same curve. Returns [P, 2]; P depends only on the counts and `scale`, so
    polylines from different control points match point for point (what a loft needs).
    """
    k = len(ctrl)
    seg = np.linalg.norm(np.diff(ctrl, axis=0), axis=1)
    out = [ctrl[:1]]
    prev = ctrl[0]
    for i in range(1, k):
        if i < k - 1:
            r = min(radii[i], 0.45 * seg[i - 1], 0.45 * seg[i])
            t1 = ctrl[i] - r * (ctrl[i] - ctrl[i - 1]) / seg[i - 1]
            t2 = ctrl[i] + r * (ctrl[i + 1] - ctrl[i]) / seg[i]
        else:
            t1 = t2 = ctrl[i]
        n_line = line_pts[i - 1] * scale + (scale - 1)
        if n_line:
            out.append(prev + _unit_steps(n_line, False) * (t1 - prev))
        if i < k - 1:
            t = _unit_steps((corner_pts[i] - 1) * scale + 1, True)
            out.append((1 - t) ** 2 * t1 + 2 * t * (1 - t) * ctrl[i] + t ** 2 * t2)
        else:
            out.append(ctrl[-1:])
        prev = t2
    return np.concatenate(out)


def mirror_ring(half: np.ndarray) -> np.ndarray:
    """Half section [n, 2] (y >= 0, from the bottom centre to the top centre) -> closed ring
    [2n - 2, 2], mirrored in y = 0."""
    return np.concatenate([half, half[-2:0:-1] * np.array([-1.0, 1.0])])


def loft(rings: list[np.ndarray], xs: np.ndarray) -> trimesh.Trimesh:
    """Closed solid through rings [M, 2] of (y, z) at increasing x [N]: quads between neighbouring
    rings, a fan cap at each end (so each end ring must be star-shaped about its mid-height centre).
    Watertight, outward faces."""
    n, m = len(rings), len(rings[0])
    verts = np.concatenate([np.column_stack([np.full(m, x), r]) for x, r in zip(xs, rings)])
    i, j = np.meshgrid(np.arange(n - 1), np.arange(m), indexing="ij")
    a, b = i * m + j, (i + 1) * m + j
    c, d = (i + 1) * m + (j + 1) % m, i * m + (j + 1) % m
    faces = [np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)]
    centres = [[xs[k], 0.0, 0.5 * (rings[k][:, 1].min() + rings[k][:, 1].max())] for k in (0, n - 1)]
    ci, jj, base = len(verts), np.arange(m), (n - 1) * m
    verts = np.concatenate([verts, centres])
    faces.append(np.column_stack([np.full(m, ci), jj, (jj + 1) % m]))  # reverses ring 0's loft edges
    faces.append(np.column_stack([np.full(m, ci + 1), base + (jj + 1) % m, base + jj]))
    mesh = trimesh.Trimesh(verts, np.concatenate(faces), process=False)
    if mesh.volume < 0:
        mesh.invert()
    return mesh


def _sheet_normals(grid: np.ndarray, outward: np.ndarray) -> np.ndarray:
    """[U, V, 3] unit normals of a point grid, turned as `sheet` describes."""
    nrm = np.cross(np.gradient(grid, axis=0), np.gradient(grid, axis=1))
    nrm /= np.linalg.norm(nrm, axis=-1, keepdims=True)
    away = outward if outward.any() else grid - np.array([grid[..., 0].mean(), 0.0, 0.6 * grid[..., 2].mean()])
    return nrm * np.sign(np.sum(nrm * away, axis=-1).mean())


def sheet(grid: np.ndarray, offset_m: float, outward: np.ndarray) -> trimesh.Trimesh:
    """Open surface through a [U, V, 3] point grid, moved `offset_m` along its normal, faces turned to
    the side of `outward` [3] (or, when that is zero, away from a point on the x axis at 0.6 of the
    grid's mean height: 'up and out' for a windscreen)."""
    nrm = _sheet_normals(grid, outward)
    nu, nv = grid.shape[:2]
    i, j = np.meshgrid(np.arange(nu - 1), np.arange(nv - 1), indexing="ij")
    a, b, c, d = i * nv + j, (i + 1) * nv + j, (i + 1) * nv + j + 1, i * nv + j + 1
    faces = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)])
    mesh = trimesh.Trimesh((grid + offset_m * nrm).reshape(-1, 3), faces, process=False)
    if np.sum(mesh.face_normals * nrm.reshape(-1, 3)[faces[:, 0]], axis=1).mean() < 0:
        mesh.invert()
    return mesh


def sheet_skirt(grid: np.ndarray, offset_m: float, depth_m: float, outward: np.ndarray,
                flare_m: float = 0.0) -> trimesh.Trimesh:
    """The band around the edge of `sheet(grid, offset_m, outward)`, from the sheet's rim down to
    `depth_m` below the grid along the same normals, its lower edge moved `flare_m` outward along the
    surface (away from the sheet's middle): closes the gap between a sheet and the surface it stands
    proud of, and covers a surface opening that reaches up to `flare_m` past the sheet's edge. Faces
    turned away from the sheet's middle."""
    nrm = _sheet_normals(grid, outward)
    nu, nv = grid.shape[:2]
    ring = [(0, j) for j in range(nv)] + [(i, nv - 1) for i in range(1, nu)] + \
           [(nu - 1, j) for j in range(nv - 2, -1, -1)] + [(i, 0) for i in range(nu - 2, 0, -1)]
    ii, jj = np.array(ring).T
    g, n = grid[ii, jj], nrm[ii, jj]
    away = g - grid.reshape(-1, 3).mean(axis=0)
    away -= np.sum(away * n, axis=1, keepdims=True) * n
    away /= np.linalg.norm(away, axis=1, keepdims=True)
    m = len(ring)
    verts = np.concatenate([g + offset_m * n, g - depth_m * n + flare_m * away])
    k = np.arange(m)
    a, b, c, d = k, (k + 1) % m, m + (k + 1) % m, m + k
    faces = np.concatenate([np.stack([a, b, c], -1), np.stack([a, c, d], -1)])
    mesh = trimesh.Trimesh(verts, faces, process=False)
    if np.sum(mesh.face_normals * (mesh.triangles_center - grid.reshape(-1, 3).mean(axis=0)), axis=1).mean() < 0:
        mesh.invert()
    return mesh


def resample_between(poly: np.ndarray, key: np.ndarray, k0: float, k1: float, n: int) -> np.ndarray:
    """n points of the polyline `poly` [P, 2], evenly spaced in arc length, between where the
    non-decreasing `key` [P] equals k0 and k1."""
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(poly, axis=0), axis=1))])
    ss = np.linspace(*np.interp([k0, k1], key, s), n)
    return np.column_stack([np.interp(ss, s, poly[:, 0]), np.interp(ss, s, poly[:, 1])])


def revolve_y(profile: np.ndarray, segments: int) -> trimesh.Trimesh:
    """Solid of revolution about the y axis. profile [P, 2] of (radius, y), first and last points on
    the axis (radius 0), the others off it. Ring vertex 0 points down (-z), so a wheel of radius R
    centred at z = R touches z = 0 exactly. Watertight, outward faces."""
    ring = profile[1:-1]
    phi = np.pi + 2 * np.pi * np.arange(segments) / segments
    verts = [[0.0, profile[0, 1], 0.0]]
    for r, y in ring:
        verts.extend(np.column_stack([r * np.sin(phi), np.full(segments, y), r * np.cos(phi)]))
    verts.append([0.0, profile[-1, 1], 0.0])
    verts = np.array(verts, dtype=float)
    nr, k = len(ring), np.arange(segments)
    kn = (k + 1) % segments
    faces = [np.column_stack([np.zeros(segments, int), 1 + kn, 1 + k])]
    for q in range(nr - 1):
        a, b = 1 + q * segments, 1 + (q + 1) * segments
        faces += [np.column_stack([a + k, a + kn, b + kn]), np.column_stack([a + k, b + kn, b + k])]
    last, a = len(verts) - 1, 1 + (nr - 1) * segments
    faces.append(np.column_stack([np.full(segments, last), a + k, a + kn]))
    mesh = trimesh.Trimesh(verts, np.concatenate(faces), process=False)
    if mesh.volume < 0:
        mesh.invert()
    return mesh


def prism(polygon: np.ndarray, triangles: np.ndarray, height_m: float) -> trimesh.Trimesh:
    """Vertical extrusion of a simple polygon [P, 2] (x, y), triangulated by `triangles` [T, 3], from
    z = 0 to `height_m`. Watertight, outward faces."""
    p = len(polygon)
    verts = np.concatenate([np.column_stack([polygon, np.zeros(p)]),
                            np.column_stack([polygon, np.full(p, height_m)])])
    k = np.arange(p)
    kn = (k + 1) % p
    faces = np.concatenate([triangles[:, ::-1], triangles + p,
                            np.column_stack([k, kn, kn + p]), np.column_stack([k, kn + p, k + p])])
    mesh = trimesh.Trimesh(verts, faces, process=False)
    if mesh.volume < 0:
        mesh.invert()
    return mesh
