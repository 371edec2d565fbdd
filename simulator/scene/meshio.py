"""Mesh loading: any file trimesh reads (OBJ, GLB/glTF, STL, PLY, OFF, ...), units, axes, materials.

A folder of meshes may hold a sidecar `meshes.toml`, one table per mesh:

    [NormalCar1]
    file = "NormalCar1.glb"
    category = "sedan"           # car classes: car sedan hatchback suv sports coupe taxi pickup van
    scale_to_m = 0.01            # file units -> metres
    up = "z"                     # file axis that points up ("x", "-y", ...)
    forward = "y"                # file axis along the object's length
    material = "metal"           # optional: default material of every part
    materials = { glass = "glass", wheel = "rubber" }   # optional: part-name prefix -> material

Part names are the glTF node names, geometry names and material names (any of them may match; the
longest matching prefix wins, case-insensitive). Caller overrides beat the sidecar.

Loaded objects are normalised to the world convention: x forward (length), y left, z up, centred in
x/y with the lowest point on z = 0, in metres. A size check per category refuses implausible objects
with a hint about the scale.
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import trimesh

from ..errors import RimrError
from ..files import read_toml
from ..presets import check_keys
from .materials import get_material, material_names

log = logging.getLogger(__name__)

SIDECAR_NAME = "meshes.toml"
CAR_CATEGORIES = frozenset({"car", "sedan", "hatchback", "suv", "sports", "coupe", "taxi", "pickup",
                            "van", "wagon", "convertible"})
LBOX_CATEGORIES = frozenset({"lbox", "l-box", "box"})
#: plausible length (largest horizontal extent) per category class [m]
SIZE_LIMITS_M = {"car": (2.5, 7.0), "lbox": (0.2, 3.0), "generic": (0.05, 50.0)}
_AXES = {"x": (1, 0, 0), "y": (0, 1, 0), "z": (0, 0, 1)}
_SIDECAR_KEYS = {"file", "category", "scale_to_m", "up", "forward", "material", "materials"}


def size_class(category: str) -> str:
    """'car', 'lbox' or 'generic' for a category name."""
    c = category.lower()
    return "car" if c in CAR_CATEGORIES else "lbox" if c in LBOX_CATEGORIES else "generic"


@dataclass(frozen=True)
class Part:
    """One named triangle mesh with one material, in its owner's frame [m]."""

    name: str
    vertices: np.ndarray  #: [V, 3] float64
    faces: np.ndarray  #: [F, 3] int64
    material: str = "metal"
    aliases: tuple[str, ...] = ()  #: other names of the part (glTF geometry and material names)

    def __post_init__(self) -> None:
        object.__setattr__(self, "aliases", tuple(str(a) for a in self.aliases if a))
        v = np.ascontiguousarray(self.vertices, np.float64)
        f = np.ascontiguousarray(self.faces, np.int64)
        if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3:
            raise RimrError(f"part {self.name!r}: vertices must be [V, 3] and faces [F, 3], got "
                            f"{v.shape} and {f.shape}")
        if len(f) and (f.min() < 0 or f.max() >= len(v)):
            raise RimrError(f"part {self.name!r}: face indices outside 0..{len(v) - 1}")
        if not np.all(np.isfinite(v)):
            raise RimrError(f"part {self.name!r}: non-finite vertex coordinates")
        get_material(self.material)  # KeyError listing the materials if unknown
        object.__setattr__(self, "vertices", v)
        object.__setattr__(self, "faces", f)

    @property
    def area_m2(self) -> float:
        tri = self.vertices[self.faces]
        return float(0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1).sum())


@dataclass(frozen=True)
class MeshAsset:
    """A loaded, normalised object: parts in the object frame (x forward, z up, base on z = 0)."""

    name: str
    category: str
    parts: tuple[Part, ...]
    source: str = ""
    meta: dict = field(default_factory=dict, compare=False)  #: scale/up/forward actually used

    @property
    def bounds_m(self) -> np.ndarray:
        """[2, 3] min / max corner."""
        v = np.concatenate([p.vertices for p in self.parts])
        return np.stack([v.min(axis=0), v.max(axis=0)])

    @property
    def extents_m(self) -> np.ndarray:
        b = self.bounds_m
        return b[1] - b[0]

    def to_trimesh(self) -> trimesh.Trimesh:
        """All parts as one mesh (no processing: seams and duplicate vertices stay as they are)."""
        offsets = np.cumsum([0] + [len(p.vertices) for p in self.parts])[:-1]
        return trimesh.Trimesh(np.concatenate([p.vertices for p in self.parts]),
                               np.concatenate([p.faces + o for p, o in zip(self.parts, offsets)]),
                               process=False)


# -- sidecar -----------------------------------------------------------------------------------
def read_sidecar(folder: str | Path) -> dict[str, dict[str, Any]]:
    """The tables of `folder/meshes.toml` ({} if there is none), validated."""
    path = Path(folder) / SIDECAR_NAME
    if not path.is_file():
        return {}
    data = read_toml(path)
    for name, entry in data.items():
        if not isinstance(entry, dict):
            raise RimrError(f"{path}: [{name}] must be a table")
        check_keys(entry, _SIDECAR_KEYS, str(path), name)
        if "file" not in entry:
            raise RimrError(f"{path}: [{name}] has no 'file'")
        if "materials" in entry and not isinstance(entry["materials"], dict):
            raise RimrError(f"{path}: [{name}] materials must be a table of prefix = material")
    return data


def sidecar_entry(path: str | Path) -> tuple[str | None, dict[str, Any]]:
    """(table name, table) of the sidecar entry whose `file` is this mesh, or (None, {})."""
    path = Path(path)
    for name, entry in read_sidecar(path.parent).items():
        if entry["file"] == path.name:
            return name, entry
    return None, {}


def list_meshes(folder: str | Path) -> list[Path]:
    """Mesh files listed in a folder's sidecar, in sidecar order (all loadable files if none)."""
    folder = Path(folder)
    entries = read_sidecar(folder)
    if entries:
        return [folder / e["file"] for e in entries.values()]
    exts = {".obj", ".glb", ".gltf", ".stl", ".ply", ".off"}
    return sorted(p for p in folder.iterdir() if p.suffix.lower() in exts)


# -- axes --------------------------------------------------------------------------------------
def _axis(value: str, what: str, source: str) -> np.ndarray:
    v = str(value).strip().lower()
    sign = -1.0 if v.startswith("-") else 1.0
    key = v.lstrip("+-")
    if key not in _AXES:
        raise RimrError(f"{source}: {what} = {value!r} must be one of x, y, z, -x, -y, -z")
    return sign * np.array(_AXES[key], float)


def axes_rotation(up: str, forward: str, source: str = "mesh") -> np.ndarray:
    """3x3 rotation taking file axes to the world convention (forward -> +x, up -> +z)."""
    u, f = _axis(up, "up", source), _axis(forward, "forward", source)
    if abs(float(u @ f)) > 0.5:
        raise RimrError(f"{source}: up = {up!r} and forward = {forward!r} must be different axes")
    return np.stack([f, np.cross(u, f), u])  # rows: new x, y, z in file coordinates


# -- materials ---------------------------------------------------------------------------------
def assign_material(names: tuple[str, ...], default: str, prefixes: dict[str, str]) -> str:
    """The material for a part known by `names`: the longest prefix in `prefixes` matching any name."""
    best, best_len = default, -1
    for prefix, material in prefixes.items():
        p = prefix.lower()
        if len(p) > best_len and any(n.lower().startswith(p) for n in names if n):
            best, best_len = material, len(p)
    return best


def _check_material(name: str, source: str) -> str:
    try:
        get_material(name)
    except KeyError:
        raise RimrError(f"{source}: unknown material {name!r} (materials: {', '.join(material_names())})") \
            from None
    return name


# -- loading -----------------------------------------------------------------------------------
def load_mesh(path: str | Path, *, name: str | None = None, category: str | None = None,
              scale_to_m: float | None = None, up: str | None = None, forward: str | None = None,
              material: str | None = None, materials: dict[str, str] | None = None,
              check_size: bool = True) -> MeshAsset:
    """Load a mesh file, apply its sidecar entry and the overrides, normalise, check the size."""
    path = Path(path)
    if not path.is_file():
        raise RimrError(f"{path}: mesh file not found")
    table, entry = sidecar_entry(path)
    is_gltf = path.suffix.lower() in (".glb", ".gltf")
    # glTF's own convention is +y up, +z forward; other formats are taken as already in ours
    opts = {"category": "generic", "scale_to_m": 1.0, "up": "y" if is_gltf else "z",
            "forward": "z" if is_gltf else "x", "material": "metal", "materials": {}}
    opts.update(entry)
    for key, value in (("category", category), ("scale_to_m", scale_to_m), ("up", up),
                       ("forward", forward), ("material", material), ("materials", materials)):
        if value is not None:
            opts[key] = value
    try:
        scene = trimesh.load(str(path), force="scene")
    except Exception as exc:  # trimesh raises many types for broken files; all mean "unreadable"
        raise RimrError(f"{path}: cannot read mesh ({type(exc).__name__}: {exc})") from None
    return from_trimesh(scene, name=name or table or path.stem, category=str(opts["category"]),
                        scale_to_m=opts["scale_to_m"], up=opts["up"], forward=opts["forward"],
                        material=opts["material"], materials=opts["materials"], source=str(path),
                        check_size=check_size)


def from_trimesh(obj: trimesh.Trimesh | trimesh.Scene, *, name: str, category: str = "generic",
                 scale_to_m: float = 1.0, up: str = "z", forward: str = "x", material: str = "metal",
                 materials: dict[str, str] | None = None, source: str = "",
                 check_size: bool = True) -> MeshAsset:
    """Build a normalised `MeshAsset` from a trimesh mesh or scene (parts keep their node names)."""
    source = source or name
    if not (isinstance(scale_to_m, (int, float)) and math.isfinite(scale_to_m) and scale_to_m > 0):
        raise RimrError(f"{source}: scale_to_m must be a positive number, got {scale_to_m!r}")
    _check_material(material, source)
    prefixes = {str(k): _check_material(str(v), source) for k, v in (materials or {}).items()}
    rot = axes_rotation(up, forward, source) * float(scale_to_m)
    raw: list[tuple[tuple[str, ...], np.ndarray, np.ndarray]] = []
    if isinstance(obj, trimesh.Trimesh):
        mat = getattr(getattr(obj.visual, "material", None), "name", None)
        raw.append(((name, mat or ""), np.asarray(obj.vertices, float), np.asarray(obj.faces)))
    elif isinstance(obj, trimesh.Scene):
        for node in obj.graph.nodes_geometry:
            transform, geom_name = obj.graph[node]
            geom = obj.geometry.get(geom_name)
            if not isinstance(geom, trimesh.Trimesh):
                log.debug("%s: skipping non-triangle geometry %s", source, geom_name)
                continue
            mat = getattr(getattr(geom.visual, "material", None), "name", None) or ""
            verts = trimesh.transform_points(np.asarray(geom.vertices, float), transform)
            raw.append(((str(node), str(geom_name), str(mat)), verts, np.asarray(geom.faces)))
    else:
        raise RimrError(f"{source}: expected a triangle mesh, got {type(obj).__name__}")
    parts = []
    for names, verts, faces in raw:
        if len(faces) == 0:
            continue
        if not np.all(np.isfinite(verts)):
            raise RimrError(f"{source}: part {names[0]!r} has non-finite vertex coordinates")
        v = verts @ rot.T
        tri = v[faces]
        keep = np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1) > 0
        if not keep.any():
            continue
        parts.append(Part(names[0], v, faces[keep], assign_material(names, material, prefixes), names[1:]))
    if not parts:
        raise RimrError(f"{source}: no triangles in the file (empty or not a surface mesh)")
    allv = np.concatenate([p.vertices for p in parts])
    lo, hi = allv.min(axis=0), allv.max(axis=0)
    shift = np.array([-(lo[0] + hi[0]) / 2, -(lo[1] + hi[1]) / 2, -lo[2]])
    parts = [Part(p.name, p.vertices + shift, p.faces, p.material, p.aliases) for p in parts]
    asset = MeshAsset(name, category, tuple(parts), source,
                      {"scale_to_m": float(scale_to_m), "up": up, "forward": forward, "material": material,
                       "materials": prefixes})
    if check_size:
        check_plausible_size(asset)
    return asset


def check_plausible_size(asset: MeshAsset) -> None:
    """Refuse an object whose length does not fit its category, with a hint about the scale."""
    ext = asset.extents_m
    length = float(max(ext[0], ext[1]))
    cls = size_class(asset.category)
    lo, hi = SIZE_LIMITS_M[cls]
    if lo <= length <= hi:
        if cls == "car" and ext[1] > ext[0]:
            log.warning("%s: wider (%.2f m) than long (%.2f m); is 'forward' right?", asset.source,
                        ext[1], ext[0])
        return
    label = Path(asset.source).name or asset.name
    scale = float(asset.meta.get("scale_to_m", 1.0))
    raw = length / scale  # the length in file units
    hint = f"; scale_to_m would need to be about {math.sqrt(lo * hi) / raw:.3g}"
    for unit_scale, unit in ((0.001, "mm"), (0.01, "cm"), (0.0254, "inch"), (0.1, "dm"), (1.0, "m")):
        if unit_scale != scale and lo <= raw * unit_scale <= hi:
            hint = (f"; is scale_to_m = {unit_scale} ({unit}) missing?" if scale == 1.0 else
                    f"; scale_to_m = {scale:g} looks wrong, {unit_scale} ({unit}) gives "
                    f"{raw * unit_scale:.2f} m")
            break
    raise RimrError(f"{label}: {length:.1f} m long for a {asset.category} (expected {lo:g}-{hi:g} m)"
                    f"{hint}")
