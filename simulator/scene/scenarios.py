"""Scenario presets: what surrounds the object, how it is posed, and the scene of one sample.

    config = load_scenario("cars")                       # or a TOML file, see below
    scene, object_pose = build_scene(config, asset, seed, rig, orientation=k)

Presets (simulator/scene/presets/*.toml): `cars` (road surface, car at the rig centre, yaw in 5 degree
steps with +-5 degree jitter), `lbox-lab` (floor, four walls, the L-box and a moving distractor: a
small robot with a tall flag at a random place per sample), `free-space` (nothing but the object).
A TOML file may name a `base` preset (simulator/presets.py) and override any field:

    base = "cars"
    ground_material = "concrete"
    yaw_step_deg = 10.0

The scene of a sample depends on (config, asset, seed, rig, orientation) only.
"""
from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import RimrError
from ..presets import PresetKind, check_keys, deep_merge, is_file_reference, load
from ..geometry import yaw_pose
from .lbox import FLAG_ROBOT_MATERIALS, make_flag_robot
from .materials import get_material, material_names
from .meshio import MeshAsset, Part, from_trimesh, matching_word
from ..radar.rig import Rig
from .scene import Scene, SceneObject, make_ground, make_wall

#: object ids: the target is 0, clutter from 1, walls from 100, the ground 1000
TARGET_ID, CLUTTER_ID0, WALL_ID0, GROUND_ID = 0, 1, 100, 1000

@dataclass(frozen=True)
class ScenarioConfig:
    """Everything about a sample's scene apart from the object mesh and the rig."""

    name: str = "cars"
    ground: bool = True
    ground_material: str = "asphalt"
    ground_size_m: tuple[float, float] = (24.0, 24.0)
    #: the material of object parts that neither the mesh's sidecar nor a part rule names ("" = metal)
    object_material: str = ""
    #: word of a part name -> material, for object parts the mesh's sidecar does not name (`part_material`)
    part_materials: dict = field(default_factory=dict)
    yaw_step_deg: float = 5.0  #: orientation k has yaw k * yaw_step_deg ...
    yaw_jitter_deg: float = 5.0  #: ... plus a uniform jitter in +-yaw_jitter_deg
    position_jitter_m: float = 0.0  #: uniform x/y offset of the object from the rig centre
    room_size_m: tuple[float, float] | None = None  #: walls on the edges of this rectangle (centred)
    wall_height_m: float = 3.0
    wall_material: str = "drywall"
    distractor: bool = False  #: the flag robot of the paper's lab
    distractor_radius_m: tuple[float, float] = (1.3, 3.0)  #: its distance from the centre
    distractor_material: str = "metal"

    def __post_init__(self) -> None:
        object.__setattr__(self, "ground_size_m", tuple(float(v) for v in self.ground_size_m))
        object.__setattr__(self, "distractor_radius_m", tuple(float(v) for v in self.distractor_radius_m))
        if self.room_size_m is not None:
            object.__setattr__(self, "room_size_m", tuple(float(v) for v in self.room_size_m))
            if len(self.room_size_m) != 2 or min(self.room_size_m) <= 0:
                raise RimrError(f"scenario {self.name}: room_size_m must be two positive numbers")
        mats = [self.ground_material, self.wall_material, self.distractor_material,
                *self.part_materials.values()] + ([self.object_material] if self.object_material else [])
        for m in mats:
            try:
                get_material(m)
            except KeyError as exc:
                raise RimrError(f"scenario {self.name}: {exc.args[0]}") from None
        if self.yaw_step_deg <= 0 or self.yaw_jitter_deg < 0 or self.position_jitter_m < 0:
            raise RimrError(f"scenario {self.name}: yaw_step_deg must be > 0, jitters >= 0")
        lo, hi = self.distractor_radius_m
        if not 0 <= lo <= hi:
            raise RimrError(f"scenario {self.name}: distractor_radius_m {self.distractor_radius_m} "
                            "must be increasing and >= 0")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


#: registered material names: a part named exactly one of them is made of it (`part_material`)
MATERIAL_NAMES = frozenset(material_names())

#: the scenario presets shipped in simulator/scene/presets/ (the name of each is its file name)
SCENARIO_PRESETS = PresetKind("scenario", "rimr.simulator.scene")


def scenario_names() -> list[str]:
    return SCENARIO_PRESETS.names()


def load_scenario(name_or_path: str | Path, overrides: dict[str, Any] | None = None) -> ScenarioConfig:
    """A preset by name or a TOML file (optionally `base = "<preset or file>"`), then `overrides`.

    A file without a base starts from the `ScenarioConfig` defaults; its name defaults to the file
    name without `.toml`."""
    data, source = load(SCENARIO_PRESETS, name_or_path, own_keys=("name",))
    data.setdefault("name", Path(name_or_path).stem if is_file_reference(name_or_path) else str(name_or_path))
    data = deep_merge(data, overrides or {})
    check_keys(data, [f.name for f in dataclasses.fields(ScenarioConfig)], source)
    try:
        return ScenarioConfig(**data)
    except TypeError as exc:
        raise RimrError(f"{source}: {exc}") from None


def part_material(config: ScenarioConfig, part: Part) -> tuple[str, str]:
    """(material, why) of an object part in this scenario. The mesh's sidecar wins where it names
    the part (a `materials` prefix) or the mesh (`material`); then a name of the part that is exactly
    a material's name (a glTF material called "rubber"); otherwise the scenario's part rules
    (the longest rule that starts a word of any of the part's names, `meshio.matching_word`), then
    its `object_material`, then the built-in default."""
    if part.assigned == "part":
        return part.material, "sidecar materials prefix"
    if part.assigned == "mesh":
        return part.material, "sidecar material"
    named = [n for n in part.names if n.lower() in MATERIAL_NAMES]
    if named:  # a part or glTF material named exactly after a material ("rubber") says what it is
        return named[0].lower(), f"named {named[0]!r}"
    prefix = matching_word(part.names, config.part_materials)
    if prefix is not None:
        return config.part_materials[prefix], f"scenario {config.name} rule {prefix!r}"
    if config.object_material:
        return config.object_material, f"scenario {config.name} object_material"
    return part.material, "default"


def _object_parts(config: ScenarioConfig, asset: MeshAsset) -> tuple[Part, ...]:
    return tuple(dataclasses.replace(p, material=part_material(config, p)[0]) for p in asset.parts)


def _flag_robot(config: ScenarioConfig, rng: np.random.Generator) -> MeshAsset:
    return from_trimesh(make_flag_robot(rng), name="flag-robot", category="generic",
                        material=config.distractor_material, materials=FLAG_ROBOT_MATERIALS)


def build_scene(config: ScenarioConfig, asset: MeshAsset, seed: int, rig: Rig,
                orientation: int | None = None) -> tuple[Scene, np.ndarray]:
    """The scene of one sample and the object's pose (object-to-world 4x4).

    orientation k gives yaw k * yaw_step_deg (+ jitter); None draws k from the seed.
    """
    rng = np.random.default_rng(np.random.SeedSequence([int(seed) & 0xFFFFFFFF, int(seed) >> 32 & 0xFFFFFFFF]))
    steps = max(1, int(round(360.0 / config.yaw_step_deg)))
    k = int(rng.integers(steps)) if orientation is None else int(orientation)
    yaw = math.radians(k * config.yaw_step_deg + rng.uniform(-config.yaw_jitter_deg, config.yaw_jitter_deg))
    cx, cy = rig.views.center_m
    dx, dy = rng.uniform(-config.position_jitter_m, config.position_jitter_m, 2) if config.position_jitter_m \
        else (0.0, 0.0)
    pose = yaw_pose(yaw, (cx + dx, cy + dy, 0.0))
    objects = [SceneObject(TARGET_ID, asset.name, _object_parts(config, asset), pose, "object", asset.category)]
    if config.distractor:
        robot = _flag_robot(config, rng)
        ext = asset.extents_m
        clear = 0.5 * math.hypot(ext[0], ext[1]) + 0.5 * math.hypot(*robot.extents_m[:2])
        lo, hi = max(config.distractor_radius_m[0], clear), max(config.distractor_radius_m[1], clear)
        r = math.sqrt(rng.uniform(lo ** 2, hi ** 2))  # uniform by area in the annulus
        phi = rng.uniform(0.0, 2.0 * math.pi)
        rpose = yaw_pose(rng.uniform(0.0, 2.0 * math.pi), (cx + r * math.cos(phi), cy + r * math.sin(phi), 0.0))
        objects.append(SceneObject.from_asset(robot, CLUTTER_ID0, rpose, role="clutter"))
    if config.room_size_m is not None:
        hx, hy = config.room_size_m[0] / 2, config.room_size_m[1] / 2
        corners = [(cx - hx, cy - hy), (cx + hx, cy - hy), (cx + hx, cy + hy), (cx - hx, cy + hy)]
        for i in range(4):
            objects.append(make_wall(WALL_ID0 + i, corners[i], corners[(i + 1) % 4], config.wall_height_m,
                                     config.wall_material, name=f"wall{i}"))
    if config.ground:
        objects.append(make_ground(GROUND_ID, config.ground_material, config.ground_size_m, (cx, cy)))
    speckle = int(rng.integers(2 ** 62))
    return Scene(tuple(objects), speckle_seed=speckle, name=config.name), pose
