"""Mesh loading: any file trimesh reads (GLB/glTF, STL, PLY, OFF, ...) and OBJ, units, axes, materials.

A folder of meshes may hold a sidecar `meshes.toml`, one table per mesh:

    [NormalCar1]
    file = "NormalCar1.glb"
    category = "sedan"           # a category of CATEGORIES (its size class is checked) or any other word
    scale_to_m = 0.01            # file units -> metres
    up = "z"                     # file axis that points up ("x", "-y", ...)
    forward = "y"                # file axis along the object's length
    material = "metal"           # optional: the material of every part `materials` does not name
    materials = { glass = "glass", wheel = "rubber" }   # optional: part-name prefix -> material
    interior = ["seat", "dash"]  # optional: part-name prefixes of interior parts (no ground truth)

Part names are the glTF node names, geometry names and material names, or an OBJ file's object,
group and `usemtl` names (any of them may match; the longest matching prefix wins,
case-insensitive). Caller overrides beat the sidecar. Each part records where its material came
from (`Part.assigned`): a `materials` prefix ("part"), the mesh's `material` ("mesh"), or nothing
(""): only then may a scenario's part rules name it (simulator/scene/scenarios.py), so a sidecar
always wins over the rules. Parts named `interior...` or matching an `interior` prefix are interior:
the radar sees them, the ground truth leaves them out (simulator/camera.py).

Loaded objects are normalised to the world convention: x forward (length), y left, z up, centred in
x/y with the lowest point on z = 0, in metres. Every vertex a face uses must be finite and every
face index valid. `mesh_checks` judges a loaded object against the size class of its category
(length, width and height) and, for vehicles, whether it stands upright; `load_mesh` refuses the
first failed check with a hint about the scale or the axes that would fit.
"""
from __future__ import annotations

import dataclasses
import logging
import math
import re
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
#: size classes: plausible (length, width, height) ranges [m] spanning real examples of each class,
#: mirrors included in the width; a category outside CATEGORIES is "generic"
SIZE_CLASSES: dict[str, tuple[tuple[float, float], tuple[float, float], tuple[float, float]]] = {
    "car": ((2.4, 6.2), (1.2, 2.4), (0.9, 2.1)),  # city cars to full-size SUVs
    "pickup": ((3.3, 6.9), (1.4, 2.7), (1.5, 2.3)),  # kei trucks to long-bed crew cabs
    "van": ((3.3, 7.6), (1.4, 2.7), (1.5, 3.1)),  # kei vans to long, high-roof panel vans and minibuses
    "ambulance": ((5.0, 8.5), (1.8, 2.9), (2.2, 3.6)),  # van and box-body (type I / III) ambulances
    "truck": ((5.0, 15.0), (2.0, 3.2), (2.3, 4.5)),  # box trucks, tractor units, fire engines, ladder trucks
    "bus": ((7.0, 18.8), (2.2, 3.2), (2.6, 4.5)),  # midibuses to articulated and double-deck buses
    "lbox": ((0.2, 3.0), (0.05, 3.0), (0.05, 3.0)),  # boxes and the paper's L-box
    "generic": ((0.05, 50.0), (0.0, 50.0), (0.0, 50.0)),
}
#: category names -> size class
CATEGORIES: dict[str, str] = {
    **dict.fromkeys(("car", "sedan", "hatchback", "suv", "sports", "coupe", "taxi", "wagon", "convertible",
                     "crossover", "police"), "car"),
    "pickup": "pickup",
    **dict.fromkeys(("van", "minivan", "minibus"), "van"),
    "ambulance": "ambulance",
    **dict.fromkeys(("truck", "lorry", "box-truck", "fire-truck", "fire-engine"), "truck"),
    **dict.fromkeys(("bus", "coach"), "bus"),
    **dict.fromkeys(("lbox", "l-box", "box"), "lbox"),
}
#: size classes of vehicles: they must also stand upright
VEHICLE_CLASSES = frozenset({"car", "pickup", "van", "ambulance", "truck", "bus"})
#: part-name prefix of interior parts (seats, dashboard): in the radar scene, not in the ground truth
INTERIOR_PREFIX = "interior"
#: part-name prefixes that mark wheels, for the upright check
WHEEL_PREFIXES = ("wheel", "tire", "tyre")
#: file units that the size hint tries: metres per file unit
UNIT_SCALES = ((0.001, "mm"), (0.01, "cm"), (0.0254, "inch"), (0.1, "dm"), (1.0, "m"))
#: the material of a part nothing names
DEFAULT_MATERIAL = "metal"
_AXES = {"x": (1, 0, 0), "y": (0, 1, 0), "z": (0, 0, 1)}
_SIDECAR_KEYS = {"file", "category", "scale_to_m", "up", "forward", "material", "materials", "interior"}
MESH_SUFFIXES = (".obj", ".glb", ".gltf", ".stl", ".ply", ".off")


def size_class(category: str) -> str:
    """The size class of a category name (SIZE_CLASSES; "generic" for any other name)."""
    return CATEGORIES.get(str(category).lower(), "generic")


@dataclass(frozen=True)
class Part:
    """One named triangle mesh with one material, in its owner's frame [m]."""

    name: str
    vertices: np.ndarray  #: [V, 3] float64
    faces: np.ndarray  #: [F, 3] int64
    material: str = "metal"
    aliases: tuple[str, ...] = ()  #: other names of the part (glTF geometry and material names)
    #: where `material` came from: "part" (a sidecar `materials` prefix), "mesh" (the sidecar's
    #: `material`), or "" (nothing said: scenario rules may name it)
    assigned: str = ""
    #: an interior part (seats, dashboard): radar scene only, never ground truth
    interior: bool = False

    @property
    def names(self) -> tuple[str, ...]:
        return (self.name, *self.aliases)

    def __post_init__(self) -> None:
        object.__setattr__(self, "aliases", tuple(dict.fromkeys(str(a) for a in self.aliases
                                                                 if a and str(a) != self.name)))
        if self.assigned not in ("", "mesh", "part"):
            raise ValueError(f"part {self.name!r}: assigned must be '', 'mesh' or 'part', got {self.assigned!r}")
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
        if not isinstance(entry["file"], str) or Path(entry["file"]).name != entry["file"]:
            raise RimrError(f"{path}: [{name}] file must be a file name in the folder, got {entry['file']!r}")
        if "materials" in entry and not isinstance(entry["materials"], dict):
            raise RimrError(f"{path}: [{name}] materials must be a table of prefix = material")
        interior = entry.get("interior", [])
        if not isinstance(interior, list) or not all(isinstance(v, str) and v for v in interior):
            raise RimrError(f"{path}: [{name}] interior must be a list of part-name prefixes")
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
    return sorted(p for p in folder.iterdir() if p.suffix.lower() in MESH_SUFFIXES)


def mesh_files(paths) -> list[Path]:
    """Mesh files of files and folders (a folder: the meshes its sidecar lists, else every mesh
    file in it), in order; a missing path or an empty folder is a RimrError."""
    files: list[Path] = []
    for p in map(Path, paths):
        if p.is_dir():
            found = list_meshes(p)
            if not found:
                raise RimrError(f"{p}: no mesh files in the folder")
            files += found
        elif p.is_file():
            files.append(p)
        else:
            raise RimrError(f"{p}: mesh file or folder not found")
    for f in files:
        if not f.is_file():
            raise RimrError(f"{f}: mesh file not found (listed in {f.parent / SIDECAR_NAME})")
    return files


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
def matching_prefix(names: tuple[str, ...], prefixes) -> str | None:
    """The longest of `prefixes` that starts any of `names` (case-insensitive), or None."""
    best = None
    for prefix in prefixes:
        p = str(prefix).lower()
        if (best is None or len(p) > len(best)) and any(n.lower().startswith(p) for n in names if n):
            best = str(prefix)
    return best


def name_words(name: str) -> list[str]:
    """The words of a part name, lower case: split at non-letters and at camel-case humps
    ("NormalCar1_FrontRightWheel_1" -> normal, car, 1, front, right, wheel, 1)."""
    return [w.lower() for w in re.findall(r"[A-Z]+(?![a-z])|[A-Z]?[a-z]+|\d+", str(name))]


def matching_word(names: tuple[str, ...], words) -> str | None:
    """The longest of `words` that starts a word of any of `names` (`name_words`), or None."""
    best = None
    found = {w for n in names if n for w in name_words(n)}
    for word in words:
        k = str(word).lower()
        if (best is None or len(k) > len(best)) and any(f.startswith(k) for f in found):
            best = str(word)
    return best


def assign_material(names: tuple[str, ...], default: str, prefixes: dict[str, str]) -> str:
    """The material for a part known by `names`: the longest prefix in `prefixes` matching any name."""
    prefix = matching_prefix(names, prefixes)
    return default if prefix is None else prefixes[prefix]


def _check_material(name: str, source: str) -> str:
    try:
        get_material(name)
    except KeyError:
        raise RimrError(f"{source}: unknown material {name!r} (materials: {', '.join(material_names())})") \
            from None
    return name


# -- reading files -----------------------------------------------------------------------------
#: one part as read from a file: (names, vertices [V, 3] in the file frame, faces [F, 3])
RawPart = tuple[tuple[str, ...], np.ndarray, np.ndarray]


def read_obj(path: str | Path) -> list[RawPart]:
    """The parts of a Wavefront OBJ file: one per run of faces with the same object (`o`), group
    (`g`) and material (`usemtl`), named by all three, so the names survive without the .mtl file.
    Polygons become triangle fans; negative (relative) indices are resolved; a bad number or an
    index outside the vertices is a RimrError naming the line."""
    path = Path(path)
    try:
        text = path.read_bytes().decode("utf-8")
    except UnicodeDecodeError:
        raise RimrError(f"{path}: not a text OBJ file (binary data or not UTF-8)") from None
    vertices: list[tuple[float, float, float]] = []
    runs: dict[tuple[str, str, str], list[list[int]]] = {}
    obj = group = mtl = ""
    for number, line in enumerate(text.splitlines(), 1):
        words = line.split("#", 1)[0].split()
        if not words:
            continue
        tag = words[0]
        try:
            if tag == "v":
                if len(words) < 4:
                    raise ValueError("a vertex needs x y z")
                vertices.append((float(words[1]), float(words[2]), float(words[3])))
            elif tag == "f":
                if len(words) < 4:
                    raise ValueError("a face needs at least 3 vertices")
                idx = [int(w.split("/", 1)[0]) for w in words[1:]]
                n = len(vertices)
                idx = [i - 1 if i > 0 else n + i for i in idx]
                if any(not 0 <= i < n for i in idx) or 0 in (int(w.split("/", 1)[0]) for w in words[1:]):
                    raise ValueError(f"face index outside 1..{n} (the vertices defined so far)")
                run = runs.setdefault((obj, group, mtl), [])
                run += [[idx[0], idx[k], idx[k + 1]] for k in range(1, len(idx) - 1)]
            elif tag == "o":
                obj, group = " ".join(words[1:]), ""
            elif tag == "g":
                group = " ".join(words[1:])
            elif tag == "usemtl":
                mtl = " ".join(words[1:])
        except ValueError as exc:
            raise RimrError(f"{path}: line {number}: {exc} ({line.strip()[:60]!r})") from None
    v = np.asarray(vertices, float).reshape(-1, 3)
    parts = []
    for (o, g, m), faces in runs.items():
        names = tuple(dict.fromkeys(n for n in (o, g, m) if n)) or (path.stem,)
        parts.append((names, v, np.asarray(faces, np.int64)))
    return parts


def _read_with_trimesh(path: Path) -> list[RawPart]:
    """The triangle parts of any other format trimesh reads, unprocessed (nothing dropped)."""
    try:
        scene = trimesh.load(str(path), force="scene", process=False)
    except ImportError:  # trimesh reaches for an optional decoder when a file is not what it says
        raise RimrError(f"{path}: cannot read mesh: not a valid {path.suffix.lstrip('.').upper()} file") from None
    except Exception as exc:  # trimesh raises many types for broken files; all mean "unreadable"
        first = (str(exc).splitlines() or [""])[0]
        raise RimrError(f"{path}: cannot read mesh ({type(exc).__name__}: {first})") from None
    return raw_parts(scene, path.stem)


def raw_parts(obj: trimesh.Trimesh | trimesh.Scene, name: str) -> list[RawPart]:
    """The triangle parts of a trimesh mesh or scene (node transforms applied), with their names."""
    raw: list[RawPart] = []
    if isinstance(obj, trimesh.Trimesh):
        mat = getattr(getattr(obj.visual, "material", None), "name", None)
        raw.append(((name, mat or ""), np.asarray(obj.vertices, float), np.asarray(obj.faces)))
    elif isinstance(obj, trimesh.Scene):
        for node in obj.graph.nodes_geometry:
            transform, geom_name = obj.graph[node]
            geom = obj.geometry.get(geom_name)
            if not isinstance(geom, trimesh.Trimesh):
                log.debug("%s: skipping non-triangle geometry %s", name, geom_name)
                continue
            mat = getattr(getattr(geom.visual, "material", None), "name", None) or ""
            verts = trimesh.transform_points(np.asarray(geom.vertices, float), transform)
            raw.append(((str(node), str(geom_name), str(mat)), verts, np.asarray(geom.faces)))
    else:
        raise RimrError(f"{name}: expected a triangle mesh, got {type(obj).__name__}")
    return raw


def read_parts(path: str | Path) -> list[RawPart]:
    """The raw parts of a mesh file (file frame and units), or a RimrError naming the file."""
    path = Path(path)
    if not path.is_file():
        raise RimrError(f"{path}: mesh file not found")
    if path.suffix.lower() == ".obj":
        return read_obj(path)
    return _read_with_trimesh(path)


# -- loading -----------------------------------------------------------------------------------
@dataclass(frozen=True)
class MeshOptions:
    """The import settings of one mesh file and where each came from ("sidecar", "override",
    or the default's reason)."""

    name: str
    category: str
    scale_to_m: float
    up: str
    forward: str
    material: str | None  #: the mesh's own default material, or None when nothing names one
    materials: dict
    interior: tuple[str, ...]
    sources: dict  #: option -> where it came from


def mesh_options(path: str | Path, *, name: str | None = None, **overrides: Any) -> MeshOptions:
    """The settings `load_mesh` uses for a file: defaults, then its sidecar entry, then `overrides`
    (category, scale_to_m, up, forward, material, materials, interior; None = not given)."""
    path = Path(path)
    table, entry = sidecar_entry(path)
    unknown = set(overrides) - (_SIDECAR_KEYS - {"file"})
    if unknown:
        raise TypeError(f"unknown mesh option(s) {sorted(unknown)}")
    is_gltf = path.suffix.lower() in (".glb", ".gltf")
    # glTF's own convention is +y up, +z forward; other formats are taken as already in ours
    opts: dict[str, Any] = {"category": "generic", "scale_to_m": 1.0, "up": "y" if is_gltf else "z",
                            "forward": "z" if is_gltf else "x", "material": None, "materials": {}, "interior": []}
    default_why = "glTF default" if is_gltf else "default"
    sources = {k: default_why if k in ("up", "forward") else "default" for k in opts}
    for given, why in ((entry, "sidecar"), (overrides, "override")):
        for key, value in given.items():
            if key != "file" and value is not None:
                opts[key], sources[key] = value, why
    return MeshOptions(name or table or path.stem, str(opts["category"]), opts["scale_to_m"], str(opts["up"]),
                       str(opts["forward"]), opts["material"], dict(opts["materials"]), tuple(opts["interior"]),
                       sources)


def load_mesh(path: str | Path, *, name: str | None = None, category: str | None = None,
              scale_to_m: float | None = None, up: str | None = None, forward: str | None = None,
              material: str | None = None, materials: dict[str, str] | None = None,
              interior: list[str] | None = None, check_size: bool = True) -> MeshAsset:
    """Load a mesh file, apply its sidecar entry and the overrides, normalise, check it
    (`mesh_checks`; the first failed check is a RimrError)."""
    path = Path(path)
    o = mesh_options(path, name=name, category=category, scale_to_m=scale_to_m, up=up, forward=forward,
                     material=material, materials=materials, interior=interior)
    return build_asset(read_parts(path), o, source=str(path), check=check_size)


def from_trimesh(obj: trimesh.Trimesh | trimesh.Scene, *, name: str, category: str = "generic",
                 scale_to_m: float = 1.0, up: str = "z", forward: str = "x", material: str | None = None,
                 materials: dict[str, str] | None = None, interior: tuple[str, ...] = (), source: str = "",
                 check_size: bool = True) -> MeshAsset:
    """Build a normalised `MeshAsset` from a trimesh mesh or scene (parts keep their node names)."""
    o = MeshOptions(name, category, scale_to_m, up, forward, material, dict(materials or {}), tuple(interior),
                    {})
    return build_asset(raw_parts(obj, name), o, source=source or name, check=check_size)


def build_asset(raw: list[RawPart], o: MeshOptions, *, source: str, check: bool = True) -> MeshAsset:
    """Parts in the file frame -> a normalised, checked `MeshAsset` (see the module docstring)."""
    scale = o.scale_to_m
    if isinstance(scale, bool) or not (isinstance(scale, (int, float)) and math.isfinite(scale) and scale > 0):
        raise RimrError(f"{source}: scale_to_m must be a positive number, got {scale!r}")
    if o.material is not None:
        _check_material(o.material, source)
    prefixes = {str(k): _check_material(str(v), source) for k, v in o.materials.items()}
    file_axes = axes_rotation(o.up, o.forward, source)
    rot = file_axes * float(scale)
    parts, file_lo, file_hi = [], np.full(3, np.inf), np.full(3, -np.inf)
    for names, verts, faces in raw:
        faces = np.asarray(faces)
        if len(faces) == 0:
            continue
        if faces.ndim != 2 or faces.shape[1] != 3 or not np.issubdtype(faces.dtype, np.integer):
            raise RimrError(f"{source}: part {names[0]!r} has faces that are not index triples")
        if faces.min() < 0 or faces.max() >= len(verts):
            raise RimrError(f"{source}: part {names[0]!r} has face indices outside 0..{len(verts) - 1}")
        used = np.unique(faces)
        if not np.all(np.isfinite(verts[used])):
            bad = int(used[~np.all(np.isfinite(verts[used]), axis=1)][0])
            raise RimrError(f"{source}: part {names[0]!r} has a non-finite vertex (vertex {bad}: "
                            f"{verts[bad].tolist()})")
        v_file = verts[used]
        faces = np.searchsorted(used, faces)  # only the vertices the faces use
        file_lo, file_hi = np.minimum(file_lo, v_file.min(axis=0)), np.maximum(file_hi, v_file.max(axis=0))
        v = v_file @ rot.T
        tri = v[faces]
        keep = np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1) > 0
        if not keep.any():
            continue
        prefix = matching_prefix(names, prefixes)
        if prefix is not None:
            mat, assigned = prefixes[prefix], "part"
        elif o.material is not None:
            mat, assigned = o.material, "mesh"
        else:
            mat, assigned = DEFAULT_MATERIAL, ""
        inside = matching_prefix(names, (INTERIOR_PREFIX, *o.interior)) is not None
        parts.append(Part(names[0], v, faces[keep], mat, names[1:], assigned, inside))
    if not parts:
        raise RimrError(f"{source}: no triangles in the file (empty or not a surface mesh)")
    allv = np.concatenate([p.vertices for p in parts])
    lo, hi = allv.min(axis=0), allv.max(axis=0)
    shift = np.array([-(lo[0] + hi[0]) / 2, -(lo[1] + hi[1]) / 2, -lo[2]])
    parts = [dataclasses.replace(p, vertices=p.vertices + shift) for p in parts]
    meta = {"scale_to_m": float(scale), "up": o.up, "forward": o.forward, "material": o.material,
            "materials": prefixes, "interior": list(o.interior), "sources": dict(o.sources),
            "file_extents": (file_hi - file_lo).tolist()}
    asset = MeshAsset(o.name, o.category, tuple(parts), source, meta)
    if check:
        check_plausible_size(asset)
    return asset


# -- checks ------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Verdict:
    """One check of a loaded object: level "ok", "warning", "error" or "skipped" (not judged, as an
    earlier check failed), and what it found."""

    check: str
    level: str
    message: str


def _fits(size: np.ndarray, limits) -> bool:
    return all(lo <= v <= hi for v, (lo, hi) in zip(size, limits))


def _size_text(size) -> str:
    return " x ".join(f"{v:.2f}" for v in size) + " m"


def _range_text(limits) -> str:
    return ", ".join(f"{what} {lo:g}-{hi:g}" for what, (lo, hi) in zip("LWH", limits)) + " m"


def _typicality(size: np.ndarray, limits) -> float:
    """How far a size lies from the middle of its class (0 = the geometric middle of every range)."""
    return float(sum(abs(math.log(max(v, 1e-9) / math.sqrt(max(lo, 1e-3) * hi))) / math.log(hi / max(lo, 1e-3))
                     for v, (lo, hi) in zip(size, limits)))


def _fitting_import(asset: MeshAsset, limits) -> str | None:
    """A hint naming the unit and / or axes under which the file's extents fit `limits`, or None.

    Of every unit of UNIT_SCALES and every choice of up and forward axis that fits, the one nearest
    the middle of the ranges is named (fewer changes first on a tie), and a second one with other
    axes when it is nearly as typical: a car lying on its side can fit a car's ranges too."""
    meta = asset.meta
    raw = np.asarray(meta.get("file_extents", asset.extents_m), float)
    scale = float(meta.get("scale_to_m", 1.0))
    up, fwd = str(meta.get("up", "z")), str(meta.get("forward", "x"))
    up_now, fwd_now = "xyz".index(up.lstrip("+-").lower()), "xyz".index(fwd.lstrip("+-").lower())
    unit = dict(UNIT_SCALES)
    fits = []
    for u, f in ((u, f) for u in range(3) for f in range(3) if u != f):
        for s in [scale] + [v for v, _ in UNIT_SCALES if v != scale]:
            size = np.array([raw[f], raw[3 - u - f], raw[u]]) * s
            changes = (s != scale) + ((u, f) != (up_now, fwd_now))
            if changes and _fits(size, limits):
                fits.append((round(_typicality(size, limits), 2), changes, (u, f), s, size))
    if not fits:
        return None
    fits.sort(key=lambda t: t[:2])

    def said(fit) -> str:
        _, _, (u, f), s, size = fit
        words = []
        if s != scale:
            words.append(f"scale_to_m = {s:g}" + (f" ({unit[s]})" if s in unit else ""))
        if (u, f) != (up_now, fwd_now):
            sign = "-" if u == up_now and up.startswith("-") else ""
            words.append(f"up = {sign + 'xyz'[u]!r}, forward = {'xyz'[f]!r}")
        return f"{' and '.join(words)} would give {_size_text(size)}"

    best = fits[0]
    close = [t for t in fits[1:] if t[2] != best[2] and t[0] <= best[0] + 0.15]
    return said(best) + (f" (or {said(close[0])})" if close else "")


def _upright(asset: MeshAsset) -> Verdict:
    """Is a vehicle upright? Its wheels (parts named wheel/tire/tyre) sit in its lower half; with
    no wheel parts, its roof is shorter than its base (the length of the top and bottom 15 % of its
    height, area-weighted)."""
    height = float(asset.extents_m[2])
    wheels = [p for p in asset.parts if matching_prefix(p.names, WHEEL_PREFIXES) is not None]
    up = str(asset.meta.get("up", "z"))
    flip = up[1:] if up.startswith("-") else "-" + up.lstrip("+")
    if wheels:
        tri = np.concatenate([p.vertices[p.faces] for p in wheels])
        area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
        centre_z = float((tri.mean(axis=1)[:, 2] * area).sum() / max(area.sum(), 1e-30))
        if centre_z > 0.5 * height:
            return Verdict("upright", "error", f"upside down: its wheels sit at {centre_z:.2f} m of its "
                                               f"{height:.2f} m height; is up = {flip!r}?")
        return Verdict("upright", "ok", f"upright (wheels at {centre_z:.2f} m)")
    tri = np.concatenate([p.vertices[p.faces] for p in asset.parts if not p.interior] or
                         [p.vertices[p.faces] for p in asset.parts])
    points = tri.mean(axis=1)
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)

    def band_length(mask: np.ndarray) -> float:
        if area[mask].sum() <= 0:
            return 0.0
        x = points[mask, 0]
        order = np.argsort(x)
        cum = np.cumsum(area[mask][order]) / area[mask].sum()
        return float(x[order][np.searchsorted(cum, 0.98)] - x[order][np.searchsorted(cum, 0.02)])

    top = band_length(points[:, 2] > 0.85 * height)
    base = band_length(points[:, 2] < 0.15 * height)
    if top > 1.2 * base:
        return Verdict("upright", "error", f"looks upside down: its top is {top:.2f} m long, its base "
                                           f"{base:.2f} m; is up = {flip!r}?")
    return Verdict("upright", "ok", f"upright (top {top:.2f} m, base {base:.2f} m long)")


def mesh_checks(asset: MeshAsset) -> list[Verdict]:
    """Every check of a loaded object, passed or not: its size (length, width, height) against its
    category's size class, with a hint at the scale or axes that would fit, and for vehicles
    whether it stands upright."""
    size = asset.extents_m
    cls = size_class(asset.category)
    limits = SIZE_CLASSES[cls]
    verdicts = []
    what = ("long", "wide", "high")
    if cls == "generic":  # a generic object may be thin along any axis (a plate): only its largest extent counts
        k_max = int(np.argmax(size))
        bad = [] if limits[0][0] <= size[k_max] <= limits[0][1] else [k_max]
        limits = tuple(limits[0] if k == k_max else limits[k] for k in range(3))
    else:
        bad = [k for k in range(3) if not limits[k][0] <= size[k] <= limits[k][1]]
    if not bad:
        verdicts.append(Verdict("size", "ok", f"{_size_text(size)} fits class {cls} ({_range_text(limits)})"))
    else:
        k = bad[0]
        label = asset.category if asset.category != "generic" else "generic object (no category given)"
        article = "an" if label[0] in "aeiou" else "a"
        text = (f"{size[k]:.1f} m {what[k]} for {article} {label} (expected {limits[k][0]:g}-{limits[k][1]:g} m; "
                f"loaded L x W x H {_size_text(size)})")
        if cls == "generic":
            raw = np.asarray(asset.meta.get("file_extents", size), float)
            at = ", ".join(f"{unit} {raw.max() * u:.3g} m" for u, unit in UNIT_SCALES if u != 1.0)
            text += (f"; its largest file extent is {raw.max():.4g} units ({at}): name its category (e.g. "
                     f"sedan, van, truck) in {SIDECAR_NAME} for a check that knows its size")
        else:
            hint = _fitting_import(asset, limits)
            classes = [c for c, lim in SIZE_CLASSES.items() if c not in ("generic", cls) and _fits(size, lim)]
            if hint is not None:
                text += f"; {hint}"
            elif classes:
                text += f"; as loaded it fits class {', '.join(classes)}: is the category right?"
            else:
                mid = math.sqrt(limits[0][0] * limits[0][1])
                text += f"; scale_to_m would need to be about {float(asset.meta.get('scale_to_m', 1.0)) * mid / size[0]:.3g}"
        verdicts.append(Verdict("size", "error", text))
    if cls in VEHICLE_CLASSES:
        if bad:  # with the axes in doubt, top and bottom are too
            verdicts.append(Verdict("upright", "skipped", "the size check failed, so the axes may be wrong"))
        else:
            verdicts.append(_upright(asset))
    return verdicts


def check_plausible_size(asset: MeshAsset) -> None:
    """Refuse an object that fails a check of `mesh_checks` (the first one), with its hint; log
    the warnings."""
    for verdict in mesh_checks(asset):
        if verdict.level == "error":
            raise RimrError(f"{Path(asset.source).name or asset.name}: {verdict.message}")
        if verdict.level == "warning":
            log.warning("%s: %s", asset.source, verdict.message)
