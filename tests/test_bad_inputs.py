"""The bad-input table: every command, fed what a careless or unlucky user feeds it.

Each case runs the real command line in this process and must exit with status 2, say one line on
stderr that names the file or the option at fault, print no traceback, and leave every file as it
was: nothing new, nothing changed, nothing removed (the inputs, the shared datasets and runs, and the
case's own folder are compared before and after). The inputs are tiny meshes, datasets and runs
made here, so the whole table stays fast.
"""
from __future__ import annotations

import json
import os
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import h5py
import numpy as np
import pytest
import trimesh

from rimr.cli.main import main as rimr_main
from rimr.cli.sim import main as sim_main
from rimr.simulator.files import sha256_file

from cli_runs import run_main
from tiny_datasets import write_box_dataset, write_radar_dataset

os.environ["RIMR_CODE_REVISION"] = "test"

#: Stage-1 and Stage-2 training options that make a step take a fraction of a second
STAGE1 = ["--config", "cpu"] + [a for s in ("train.num_workers=0", "optim.batch_size=2", "task.output_size=[32, 32]",
                                             "task.perceptual_backbone=off", "train.image_every=0",
                                             "train.checkpoint_every=1000") for a in ("--set", s)]
STAGE2 = ["--config", "cpu"] + [a for s in ("task.n_points=64", "task.m_points=64", "task.mlp1=[16, 32]",
                                             "task.mlp2=[32, 64]", "task.fc_hidden=[64, 64]", "task.d_hidden=32",
                                             "optim.batch_size=4", "train.image_every=0",
                                             "train.checkpoint_every=1000") for a in ("--set", s)]


# -- shared inputs ---------------------------------------------------------------------------------
@dataclass
class Shared:
    """Everything the cases read: made once, and checked to be unchanged after every case."""

    root: Path
    meshes: Path  #: a folder with one car-sized box (sedan) and a rig file with a 32 x 24 camera
    data: Path  #: a generated dataset of that box: 2 samples (train, test), 4 views, 2 shards
    stage1_data: Path  #: point targets in two views (tiny_datasets)
    stage2_data: Path  #: boxes in four views (tiny_datasets)
    run1: Path  #: a Stage-1 run of 2 steps on stage1_data
    run2: Path  #: a Stage-2 run of 2 steps on stage2_data
    captures: Path  #: data's sample 0 exported as four DCA1000 captures


@pytest.fixture(scope="module")
def shared(tmp_path_factory, boxcar_assets) -> Shared:
    root = tmp_path_factory.mktemp("shared")
    data = root / "data"
    code = _quiet(sim_main, ["generate", "--meshes", boxcar_assets, "--out", data, "--orientations", 2, "--quality",
                             "draft", "--shard-size", 1, "--rig", boxcar_assets / "rig.toml", "--scenario",
                             "free-space", "--test-fraction", 0.5, "--workers", 1, "--gt-points", 64])
    assert code == 0
    stage1_data = write_radar_dataset(root / "s1")
    stage2_data = write_box_dataset(root / "s2")
    for stage, source, options in (("stage1", stage1_data, STAGE1), ("stage2", stage2_data, STAGE2)):
        assert _quiet(rimr_main, ["train", stage, "--data", source, "--out", root / f"run-{stage}", "--max-steps", 2,
                                  *options]) == 0
    assert _quiet(sim_main, ["export-captures", data, "--sample", 0, "--out", root / "caps"]) == 0
    return Shared(root, boxcar_assets, data, stage1_data, stage2_data, root / "run-stage1", root / "run-stage2",
                  root / "caps")


def _quiet(main, argv) -> int:
    try:
        main([str(a) for a in argv])
    except SystemExit as exc:
        return exc.code if isinstance(exc.code, int) else 1
    return 0


def snapshot(*roots: Path) -> dict[str, tuple]:
    """Every file and folder below `roots`: kind, size, modification time and content hash."""
    out = {}
    for root in roots:
        for path in sorted([root, *root.rglob("*")]):
            if path.is_dir():
                out[str(path)] = ("dir",)
            elif path.is_file():
                st = path.stat()
                out[str(path)] = ("file", st.st_size, st.st_mtime_ns, sha256_file(path))
    return out


# -- making bad inputs -----------------------------------------------------------------------------
def copy_of(source: Path, where: Path) -> Path:
    """A copy of a shared folder to damage (the shared one stays as it is)."""
    target = where / source.name
    shutil.copytree(source, target)
    return target


def edit_shard(path: Path, refresh_manifest: bool = True, **changes) -> None:
    """Change arrays of a shard in place with h5py (None removes one), as a user's script could, and
    (refresh_manifest) put the new sha256 into the manifest, so only the reader's checks can tell."""
    with h5py.File(path, "r+") as f:
        for key, value in changes.items():
            key = key.replace("__", "/")
            if value is None:
                del f[key]
            elif callable(value):
                data = value(f[key][()])
                del f[key]
                f.create_dataset(key, data=data)
            else:
                del f[key]
                f.create_dataset(key, data=value)
    if refresh_manifest:
        manifest = path.parent / "manifest.json"
        data = json.loads(manifest.read_text())
        for entry in data["shards"]:
            if entry["file"] == path.name:
                entry["sha256"], entry["bytes"] = sha256_file(path), path.stat().st_size
        manifest.write_text(json.dumps(data))


def with_nan(array: np.ndarray) -> np.ndarray:
    array = np.array(array)
    array.reshape(-1)[len(array.reshape(-1)) // 2] = np.nan
    return array


def flip_byte(path: Path, where: float = 0.5) -> None:
    raw = bytearray(path.read_bytes())
    raw[int(len(raw) * where)] ^= 0x5A
    path.write_bytes(bytes(raw))


def users_folder(ws: Path, name: str, file: str = "keep.txt") -> Path:
    """A folder of the user's own files, which no command may write into."""
    (ws / name).mkdir()
    (ws / name / file).write_text("mine")
    return ws / name


def mesh_folder(ws: Path, files: dict[str, bytes | str | trimesh.Trimesh | trimesh.Scene], sidecar: str = "") -> Path:
    folder = ws / "meshes"
    folder.mkdir()
    for name, content in files.items():
        if isinstance(content, (trimesh.Trimesh, trimesh.Scene)):
            content.export(folder / name)
        elif isinstance(content, bytes):
            (folder / name).write_bytes(content)
        else:
            (folder / name).write_text(content)
    if sidecar:
        (folder / "meshes.toml").write_text(sidecar)
    return folder


def car_glb(**transform) -> trimesh.Scene:
    from rimr.simulator.scene.cars import make_car
    scene = make_car("sedan", seed=0)
    if transform.get("scale"):
        for geometry in scene.geometry.values():
            geometry.apply_scale(transform["scale"])
    return scene


def glb_file(scene: trimesh.Scene) -> bytes:
    from rimr.simulator.scene.cars import glb_bytes
    return glb_bytes(scene)


def noise_bytes(n: int = 4000) -> bytes:
    return np.random.default_rng(7).integers(0, 256, n, dtype=np.uint8).tobytes()


# -- the table ---------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Case:
    """One bad input: `make(ws, shared)` builds it in the case's folder `ws` and returns the command
    line (a list whose first item is "sim" or "rimr"); `names(ws, shared)` is what the error line must
    contain (a string, or several): the file or the option at fault."""

    id: str
    make: Callable[[Path, Shared], list]
    names: Callable[[Path, Shared], str | tuple[str, ...]]


def gen(s: Shared, out: Path, *extra) -> list:
    return ["sim", "generate", "--meshes", s.meshes, "--out", out, "--orientations", 2, "--quality", "draft",
            "--rig", s.meshes / "rig.toml", "--scenario", "free-space", "--workers", 1, *extra]


def gen_mesh(files, sidecar="", *extra):
    """generate over a mesh folder made of `files` (and a sidecar)."""
    def make(ws, s):
        return ["sim", "generate", "--meshes", mesh_folder(ws, files, sidecar), "--out", ws / "out", "--quality",
                "draft", "--workers", 1, *extra]
    return make


def option(name):
    return lambda ws, s: name


def at(relative):
    """The error names this path below the case folder."""
    return lambda ws, s: str(ws / relative)


BOX = trimesh.creation.box((4.2, 1.8, 1.4))
BOX_SIDECAR = '[box]\nfile = "box.obj"\ncategory = "sedan"\n'

CASES: list[Case] = []


def case(id, names):
    def register(make):
        CASES.append(Case(id, make, names))
        return make
    return register


# generate: numbers --------------------------------------------------------------------------------
for _flag, _value in (("--orientations", -1), ("--orientations", 0), ("--workers", 0), ("--shard-size", 0),
                      ("--num-shards", 0), ("--gt-points", 0), ("--test-fraction", 1.5), ("--test-fraction", "nan"),
                      ("--scale-to-m", -1), ("--views", 0), ("--seed", -1), ("--orientations", "many")):
    case(f"generate {_flag} {_value}", option(_flag))(
        lambda ws, s, f=_flag, v=_value: gen(s, ws / "out", f, v))

case("generate --shard-index outside --num-shards", option("--shard-index"))(
    lambda ws, s: gen(s, ws / "out", "--num-shards", 2, "--shard-index", 2))
case("generate --quality unknown", option("--quality"))(lambda ws, s: gen(s, ws / "out", "--quality", "ultra"))
case("generate --backend unknown", option("--backend"))(lambda ws, s: gen(s, ws / "out", "--backend", "optix"))
case("generate --split paper with 7 orientations", option("--split paper"))(
    lambda ws, s: gen(s, ws / "out", "--split", "paper", "--orientations", 7))
case("generate unknown option", option("--colour"))(lambda ws, s: gen(s, ws / "out", "--colour", "red"))


# generate: output folders
@case("generate --out below a file", at("a-file/data"))
def _(ws, s):
    (ws / "a-file").write_text("mine")
    return gen(s, ws / "a-file" / "data")


@case("generate --out is a file", at("a-file"))
def _(ws, s):
    (ws / "a-file").write_text("mine")
    return gen(s, ws / "a-file")


case("generate --out a folder of the user's files", at("mine"))(
    lambda ws, s: gen(s, users_folder(ws, "mine", "thesis.tex")))


@case("generate into a dataset of another configuration", at("data"))
def _(ws, s):
    return gen(s, copy_of(s.data, ws), "--seed", 5)


case("generate --meshes missing", at("nothing"))(
    lambda ws, s: ["sim", "generate", "--meshes", ws / "nothing", "--out", ws / "out"])


# generate: meshes
case("mesh with a NaN vertex", at("meshes/nan.obj"))(
    gen_mesh({"nan.obj": "v 0 0 0\nv 4 0 0\nv 0 1.8 0\nv nan 1 1.4\nf 1 2 3\nf 1 2 4\n"}))
case("mesh with a face index past its vertices", at("meshes/bad.obj"))(
    gen_mesh({"bad.obj": "v 0 0 0\nv 4 0 0\nv 0 1.8 1.4\nf 1 2 3\nf 1 2 7\n"}))
case("random bytes named .obj", at("meshes/noise.obj"))(gen_mesh({"noise.obj": noise_bytes()}))
case("random bytes named .glb", at("meshes/noise.glb"))(gen_mesh({"noise.glb": noise_bytes()}))
case("random bytes named .stl", at("meshes/noise.stl"))(gen_mesh({"noise.stl": noise_bytes()}))
case("an OBJ without faces", at("meshes/empty.obj"))(gen_mesh({"empty.obj": "# nothing\nv 0 0 0\n"}))
case("two bad meshes and a good one: the first named, the others counted",
     lambda ws, s: (str(ws / "meshes" / "a.obj"), "(and 1 more of 3 meshes"))(
    gen_mesh({"a.obj": "v 0 0 nan\nv 1 0 0\nv 0 1 0\nf 1 2 3\n", "box.obj": BOX, "c.obj": noise_bytes()}))
case("a car in millimetres", option("box.obj"))(
    gen_mesh({"box.obj": trimesh.creation.box((4200.0, 1800.0, 1400.0))}, BOX_SIDECAR))
case("a car upside down", option("car.glb"))(
    gen_mesh({"car.glb": glb_file(car_glb())}, '[car]\nfile = "car.glb"\ncategory = "sedan"\nup = "-z"\nforward = "x"\n'))
case("a z-up glb read with glTF's axes", option("car.glb"))(
    gen_mesh({"car.glb": glb_file(car_glb(scale=100.0))}, '[car]\nfile = "car.glb"\ncategory = "sedan"\n'
                                                           'scale_to_m = 0.0254\n'))
case("a car far too tall (wrong --up override)", option("box.obj"))(
    gen_mesh({"box.obj": BOX}, BOX_SIDECAR, "--up", "x", "--forward", "z"))
case("an ambulance too long for a van", option("amb.obj"))(
    gen_mesh({"amb.obj": trimesh.creation.box((9.5, 2.4, 2.9))}, '[amb]\nfile = "amb.obj"\ncategory = "van"\n'))
case("sidecar with an unknown key", at("meshes/meshes.toml"))(
    gen_mesh({"box.obj": BOX}, BOX_SIDECAR + 'colour = "red"\n'))
case("sidecar that is not TOML", at("meshes/meshes.toml"))(gen_mesh({"box.obj": BOX}, "[box\nfile = 1\n"))
case("sidecar with an unknown material", option("box.obj"))(
    gen_mesh({"box.obj": BOX}, BOX_SIDECAR + 'material = "unobtainium"\n'))
case("sidecar with a bad up axis", option("box.obj"))(gen_mesh({"box.obj": BOX}, BOX_SIDECAR + 'up = "w"\n'))
case("sidecar interior not a list", at("meshes/meshes.toml"))(
    gen_mesh({"box.obj": BOX}, BOX_SIDECAR + 'interior = "seat"\n'))
case("sidecar lists a missing file", at("meshes/gone.obj"))(
    gen_mesh({"box.obj": BOX}, BOX_SIDECAR + '[gone]\nfile = "gone.obj"\n'))


# generate: rigs and scenarios
case("generate --rig unknown", option("no-such-rig"))(lambda ws, s: gen(s, ws / "out", "--rig", "no-such-rig"))


@case("rig file that is not TOML", at("rig.toml"))
def _(ws, s):
    (ws / "rig.toml").write_text("base = \n")
    return gen(s, ws / "out", "--rig", ws / "rig.toml")


@case("rig that aliases angles", at("rig.toml"))
def _(ws, s):
    (ws / "rig.toml").write_text('base = "3drimr-2snap"\n[array]\ngrid_unit_wavelengths = 0.75\n')
    return gen(s, ws / "out", "--rig", ws / "rig.toml")


case("generate --scenario unknown", option("no-such-scenario"))(
    lambda ws, s: gen(s, ws / "out", "--scenario", "no-such-scenario"))


@case("scenario file with an unknown key", at("scene.toml"))
def _(ws, s):
    (ws / "scene.toml").write_text('base = "cars"\nfloor = "lava"\n')
    return gen(s, ws / "out", "--scenario", ws / "scene.toml")


# mesh checks -----------------------------------------------------------------------------------------
case("meshes: a folder with a broken mesh", option("noise.obj"))(
    lambda ws, s: ["sim", "meshes", mesh_folder(ws, {"box.obj": BOX, "noise.obj": noise_bytes()},
                                                 BOX_SIDECAR + '[noise]\nfile = "noise.obj"\ncategory = "sedan"\n')])
case("meshes: a missing path", at("nothing"))(lambda ws, s: ["sim", "meshes", ws / "nothing"])


# inspect / preview / merge ----------------------------------------------------------------------------
case("inspect a missing folder", at("nothing"))(lambda ws, s: ["sim", "inspect", ws / "nothing"])


@case("inspect a folder without a manifest", at("plain/manifest.json"))
def _(ws, s):
    (ws / "plain").mkdir()
    return ["sim", "inspect", ws / "plain"]


@case("inspect a manifest that is not JSON", at("data/manifest.json"))
def _(ws, s):
    data = copy_of(s.data, ws)
    (data / "manifest.json").write_text("{ not json")
    return ["sim", "inspect", data]


@case("inspect flipped bytes (stale checksum)", at("data/shard-00001.h5"))
def _(ws, s):
    data = copy_of(s.data, ws)
    flip_byte(data / "shard-00001.h5")
    return ["sim", "inspect", data]


@case("inspect a truncated shard", at("data/shard-00001.h5"))
def _(ws, s):
    data = copy_of(s.data, ws)
    path = data / "shard-00001.h5"
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    return ["sim", "inspect", data]


@case("inspect a missing shard", at("data/shard-00000.h5"))
def _(ws, s):
    data = copy_of(s.data, ws)
    (data / "shard-00000.h5").unlink()
    return ["sim", "inspect", data]


@case("inspect a shard whose radar/if was deleted (checksum updated)", at("data/shard-00001.h5"))
def _(ws, s):
    data = copy_of(s.data, ws)
    edit_shard(data / "shard-00001.h5", radar__if=None)
    return ["sim", "inspect", data]


def nan_in_if(s: Shared, ws: Path) -> Path:
    """A copy of the shared dataset with one NaN in the first shard's radar/if (checksum updated)."""
    data = copy_of(s.data, ws)
    edit_shard(data / "shard-00000.h5", radar__if=with_nan)
    return data


case("inspect NaN in radar/if (checksum updated)", at("data/shard-00000.h5"))(
    lambda ws, s: ["sim", "inspect", nan_in_if(s, ws)])


@case("inspect a schema 1 shard", at("data/shard-00000.h5"))
def _(ws, s):
    data = copy_of(s.data, ws)
    with h5py.File(data / "shard-00000.h5", "r+") as f:
        f.attrs["schema_version"] = 1
    return ["sim", "inspect", data, "--quick"]


@case("inspect an unfinished dataset", at("data"))
def _(ws, s):
    data = copy_of(s.data, ws)
    manifest = json.loads((data / "manifest.json").read_text())
    manifest["shards"] = manifest["shards"][:1]
    manifest["num_samples"] = 1
    (data / "manifest.json").write_text(json.dumps(manifest))
    (data / "shard-00001.h5").unlink()
    return ["sim", "inspect", data]


case("preview NaN in radar/if", at("data/shard-00000.h5"))(
    lambda ws, s: ["sim", "preview", nan_in_if(s, ws), "--sample", 0, "--out", ws / "p.png"])


case("preview --sample past the end", option("--sample"))(
    lambda ws, s: ["sim", "preview", s.data, "--sample", 99, "--out", ws / "p.png"])
case("preview --out not a PNG", at("p.jpg"))(lambda ws, s: ["sim", "preview", s.data, "--out", ws / "p.jpg"])
case("merge into a folder of the user's files", at("mine"))(
    lambda ws, s: ["sim", "merge", s.data, "--out", users_folder(ws, "mine")])


@case("merge a part whose second shard is damaged", at("data/shard-00001.h5"))
def _(ws, s):
    data = copy_of(s.data, ws)
    flip_byte(data / "shard-00001.h5")
    return ["sim", "merge", data, "--out", ws / "merged"]  # shard 0 is fine: it must not be copied alone


case("merge a folder without manifests", at("plain"))(
    lambda ws, s: (ws / "plain").mkdir() or ["sim", "merge", ws / "plain", "--out", ws / "merged"])


# captures -----------------------------------------------------------------------------------------------
case("export-captures --sample past the end", option("--sample"))(
    lambda ws, s: ["sim", "export-captures", s.data, "--sample", 999, "--out", ws / "caps"])


case("export-captures into a non-empty folder", at("caps"))(
    lambda ws, s: ["sim", "export-captures", s.data, "--out", users_folder(ws, "caps")])


@case("import a truncated .bin", at("caps/sample-00000/view1.bin"))
def _(ws, s):
    caps = copy_of(s.captures, ws)
    path = caps / "sample-00000" / "view1.bin"
    path.write_bytes(path.read_bytes()[:-100])
    return ["sim", "import-captures", caps, "--out", ws / "imported"]


@case("import a sidecar whose chirp contradicts its frame", at("caps/sample-00000/view0.json"))
def _(ws, s):
    caps = copy_of(s.captures, ws)
    side = caps / "sample-00000" / "view0.json"
    meta = json.loads(side.read_text())
    meta["chirp"]["num_samples"] = 2 * meta["frame"]["num_samples"]
    side.write_text(json.dumps(meta))
    return ["sim", "import-captures", caps, "--out", ws / "imported"]


def three_of_four_views(s: Shared, ws: Path) -> Path:
    """A copy of the shared captures with the last view left out of captures.toml."""
    caps = copy_of(s.captures, ws)
    index = caps / "captures.toml"
    text = index.read_text()
    index.write_text(text[:text.rindex("  [[sample.view]]")])
    return caps


case("import 3 of 4 views", at("caps/captures.toml"))(
    lambda ws, s: ["sim", "import-captures", three_of_four_views(s, ws), "--out", ws / "imported"])


@case("import a depth PNG of the wrong size", at("caps/sample-00000/view2_depth.png"))
def _(ws, s):
    from PIL import Image
    caps = copy_of(s.captures, ws)
    Image.fromarray(np.zeros((5, 7), np.uint16)).save(caps / "sample-00000" / "view2_depth.png")
    return ["sim", "import-captures", caps, "--out", ws / "imported"]


@case("import a pose that is not a rotation", at("caps/captures.toml"))
def _(ws, s):
    caps = copy_of(s.captures, ws)
    index = caps / "captures.toml"
    text = index.read_text()
    start = text.index("sensor_to_world = ") + len("sensor_to_world = ")
    index.write_text(text[:start] + "[[2,0,0,5],[0,1,0,0],[0,0,1,1.25],[0,0,0,1]]" + text[text.index("\n", start):])
    return ["sim", "import-captures", caps, "--out", ws / "imported"]


case("import a folder without captures.toml", at("plain/captures.toml"))(
    lambda ws, s: (ws / "plain").mkdir() or ["sim", "import-captures", ws / "plain", "--out", ws / "imported"])


# targets and assets ------------------------------------------------------------------------------------
case("targets beyond the maximum range", option("--target"))(
    lambda ws, s: ["sim", "targets", "--target", "25,0,0", "--out", ws / "cal"])
case("targets with a malformed --target", option("--target"))(
    lambda ws, s: ["sim", "targets", "--target", "five,0", "--out", ws / "cal"])
case("assets cars --count 0", option("--count"))(
    lambda ws, s: ["sim", "assets", "cars", "--count", 0, "--out", ws / "cars"])
case("assets cars --types unknown", option("--types"))(
    lambda ws, s: ["sim", "assets", "cars", "--types", "sedan,tank", "--out", ws / "cars"])


# training ---------------------------------------------------------------------------------------------------
def train1(s: Shared, data, out, *extra) -> list:
    return ["rimr", "train", "stage1", "--data", data, "--out", out, *STAGE1, *extra]


def train2(s: Shared, data, out, *extra) -> list:
    return ["rimr", "train", "stage2", "--data", data, "--out", out, *STAGE2, *extra]


for _value in (0, -5):
    case(f"train --max-steps {_value}", option("--max-steps"))(
        lambda ws, s, v=_value: train2(s, s.stage2_data, ws / "run", "--max-steps", v))


@case("train stage1 on IF of 24 instead of 48 antennas", at("s1/shard-00000.h5"))
def _(ws, s):
    data = copy_of(s.stage1_data, ws)
    for name in ("shard-00000.h5", "shard-00001.h5"):
        edit_shard(data / name, radar__if=lambda x: x[:, :, :24])
    return train1(s, data, ws / "run", "--max-steps", 1)


@case("train stage2 --resume in a Stage-1 run", at("run-stage1/checkpoint.pt"))
def _(ws, s):
    return train2(s, s.stage2_data, copy_of(s.run1, ws), "--resume", "--max-steps", 3)


@case("train stage1 --resume in a Stage-2 run", at("run-stage2/checkpoint.pt"))
def _(ws, s):
    return train1(s, s.stage1_data, copy_of(s.run2, ws), "--resume", "--max-steps", 3)


@case("train --resume with a damaged checkpoint", at("run-stage2/checkpoint.pt"))
def _(ws, s):
    run = copy_of(s.run2, ws)
    flip_byte(run / "checkpoint.pt", 0.3)
    return train2(s, s.stage2_data, run, "--resume", "--max-steps", 3)


@case("train stage2 on NaN depth (checksum updated)", at("s2/shard-00000.h5"))
def _(ws, s):
    data = copy_of(s.stage2_data, ws)
    edit_shard(data / "shard-00000.h5", camera__depth=lambda d: np.where(d > 0, np.nan, d))
    return train2(s, data, ws / "run", "--max-steps", 1)


@case("train stage2 on flipped bytes (stale checksum)", at("s2/shard-00000.h5"))
def _(ws, s):
    data = copy_of(s.stage2_data, ws)
    flip_byte(data / "shard-00000.h5", 0.7)
    return train2(s, data, ws / "run", "--max-steps", 1)


case("train --data missing", at("nothing"))(lambda ws, s: train2(s, ws / "nothing", ws / "run"))
case("train --config unknown preset", option("gpu-huge"))(
    lambda ws, s: ["rimr", "train", "stage2", "--data", s.stage2_data, "--out", ws / "run", "--config", "gpu-huge"])
case("train --set a negative learning rate", option("optim.lr"))(
    lambda ws, s: train2(s, s.stage2_data, ws / "run", "--set", "optim.lr=-1"))
case("train --set an unknown key", option("optim.momentum"))(
    lambda ws, s: train2(s, s.stage2_data, ws / "run", "--set", "optim.momentum=0.9"))
case("train --split that the data does not have", option("'validation'"))(
    lambda ws, s: train2(s, s.stage2_data, ws / "run", "--split", "validation"))
case("train --variant unknown", option("--variant"))(
    lambda ws, s: train2(s, s.stage2_data, ws / "run", "--variant", "best"))


@case("train into a run folder another training holds", at("run-stage2"))
def _(ws, s):
    import fcntl
    run = copy_of(s.run2, ws)
    held = open(run / ".lock", "a")  # what a running `rimr train` holds (closed by the test after the case)
    fcntl.flock(held, fcntl.LOCK_EX)
    HELD.append(held)
    return train2(s, s.stage2_data, run, "--resume", "--max-steps", 3)


HELD: list = []


# predict / evaluate ----------------------------------------------------------------------------------------
case("predict --batch-size 0", option("--batch-size"))(
    lambda ws, s: ["rimr", "predict", "stage2", "--checkpoint", s.run2 / "checkpoint.pt", "--data", s.stage2_data,
                   "--out", ws / "pred", "--batch-size", 0])


@case("predict stage1: a corrupt chunk in a later shard (checksum updated)", at("s1/shard-00001.h5"))
def _(ws, s):
    data = copy_of(s.stage1_data, ws)
    shard = data / "shard-00001.h5"
    with h5py.File(shard, "r") as f:  # damage a byte inside radar/if's data, not the header
        offset = f["radar/if"].id.get_offset() or f["radar/if"].id.get_chunk_info(0).byte_offset
    raw = bytearray(shard.read_bytes())
    raw[offset + 64] ^= 0xFF
    shard.write_bytes(bytes(raw))
    edit_shard(shard)  # the manifest's sha256 follows: only reading the values finds it
    return ["rimr", "predict", "stage1", "--checkpoint", s.run1 / "checkpoint.pt", "--data", data, "--out",
            ws / "pred", "--workers", 2]


case("predict with a missing checkpoint", at("none.pt"))(
    lambda ws, s: ["rimr", "predict", "stage2", "--checkpoint", ws / "none.pt", "--data", s.stage2_data,
                   "--out", ws / "pred"])
case("predict stage1 with a Stage-2 checkpoint", lambda ws, s: str(s.run2 / "checkpoint.pt"))(
    lambda ws, s: ["rimr", "predict", "stage1", "--checkpoint", s.run2 / "checkpoint.pt", "--data", s.stage1_data,
                   "--out", ws / "pred"])
case("evaluate stage1 --tolerance 0", option("--tolerance"))(
    lambda ws, s: ["rimr", "evaluate", "stage1", "--checkpoint", s.run1 / "checkpoint.pt", "--data", s.stage1_data,
                   "--tolerance", 0, "--workers", 0])
case("evaluate stage2 --voxel-sizes negative", option("--voxel-sizes"))(
    lambda ws, s: ["rimr", "evaluate", "stage2", "--checkpoint", s.run2 / "checkpoint.pt", "--data", s.stage2_data,
                   "--voxel-sizes", "0.1,-1"])
case("evaluate stage2 --output-points 0", option("--output-points"))(
    lambda ws, s: ["rimr", "evaluate", "stage2", "--checkpoint", s.run2 / "checkpoint.pt", "--data", s.stage2_data,
                   "--output-points", 0])


case("predict into a folder of the user's files", at("pred"))(
    lambda ws, s: ["rimr", "predict", "stage2", "--checkpoint", s.run2 / "checkpoint.pt", "--data", s.stage2_data,
                   "--out", users_folder(ws, "pred")])


# reconstruct and reproduce -----------------------------------------------------------------------------------
def reconstruct(s: Shared, source, *extra) -> list:
    return ["rimr", "reconstruct", "--stage1", s.run1 / "checkpoint.pt", "--stage2", s.run2 / "checkpoint.pt",
            "--input", source, *extra]


case("reconstruct from 3 views", at("caps"))(
    lambda ws, s: reconstruct(s, three_of_four_views(s, ws), "--out", ws / "cloud.ply"))


case("reconstruct --sample past the end of the captures", lambda ws, s: f"{s.captures}: --sample 5")(
    lambda ws, s: reconstruct(s, s.captures, "--sample", 5, "--out", ws / "cloud.ply"))
case("reconstruct from a folder that is neither", at("plain"))(
    lambda ws, s: (ws / "plain").mkdir() or reconstruct(s, ws / "plain", "--out", ws / "cloud.ply"))
case("reproduce with an empty mesh folder", at("empty"))(
    lambda ws, s: (ws / "empty").mkdir() or ["rimr", "reproduce", "cars", "--meshes", ws / "empty", "--out",
                                             ws / "repro"])
case("reproduce with a mesh in millimetres", option("box.obj"))(
    lambda ws, s: ["rimr", "reproduce", "cars", "--out", ws / "repro", "--meshes",
                   mesh_folder(ws, {"box.obj": trimesh.creation.box((4200.0, 1800.0, 1400.0))}, BOX_SIDECAR)])
case("reproduce --workers 0", option("--workers"))(
    lambda ws, s: ["rimr", "reproduce", "cars", "--workers", 0, "--out", ws / "repro"])


def test_the_table_is_large_and_its_cases_distinct():
    assert len(CASES) >= 60
    assert len({c.id for c in CASES}) == len(CASES)


@pytest.mark.parametrize("bad", CASES, ids=[c.id for c in CASES])
def test_bad_input(bad: Case, shared: Shared, tmp_path: Path, capsys):
    ws = tmp_path / "case"
    ws.mkdir()
    argv = bad.make(ws, shared)
    tool, args = argv[0], argv[1:]
    before = snapshot(ws, shared.root, shared.meshes)
    try:
        code, out, err = run_main(sim_main if tool == "sim" else rimr_main, args, capsys)
    finally:
        while HELD:
            HELD.pop().close()
    assert code == 2, f"exit {code}\n{err[-3000:]}"
    assert "Traceback" not in err and "Traceback" not in out, err
    lines = err.splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith(("rimr-sim: error: ", "rimr: error: ")), lines[0]
    named = bad.names(ws, shared)
    for words in (named,) if isinstance(named, str) else named:
        assert words in lines[0], lines[0]
    assert snapshot(ws, shared.root, shared.meshes) == before
