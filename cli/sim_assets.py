"""rimr-sim assets: write the project's procedural meshes (cars, the L-box) with their sidecar."""
from __future__ import annotations

import logging
import tomllib
from pathlib import Path

import click

from rimr.simulator.errors import RimrError
from rimr.simulator.files import write_bytes

from .common import NON_NEGATIVE_INT, POSITIVE_INT

log = logging.getLogger(__name__)

SIDECAR = "meshes.toml"


def _toml_table(name: str, entry: dict) -> str:
    def val(v) -> str:
        if isinstance(v, dict):
            return "{ " + ", ".join(f"{k} = {val(x)}" for k, x in v.items()) + " }"
        if isinstance(v, str):
            return f'"{v}"'
        return repr(v)

    return f"[{name}]\n" + "".join(f"{k} = {val(v)}\n" for k, v in entry.items())


def sidecar_text(header: str, entries: dict[str, dict], notes: dict[str, str] | None = None) -> str:
    """meshes.toml text: a comment header, then one table per mesh (optional comment line above)."""
    notes = notes or {}
    out = [f"# {line}\n" for line in header.splitlines()]
    for name, entry in entries.items():
        out.append("\n" + (f"# {notes[name]}\n" if name in notes else "") + _toml_table(name, entry))
    return "".join(out)


def _check_out(out: Path, overwrite: bool) -> None:
    if out.exists() and not out.is_dir():
        raise RimrError(f"{out}: exists and is not a folder")
    if out.is_dir() and any(out.iterdir()) and not overwrite:
        raise RimrError(f"{out}: folder is not empty (pass --overwrite to replace the meshes in it)")


def write_files(out: Path, files: dict[str, bytes]) -> None:
    """Write every file under a temporary name, then rename it into place (meshes.toml last), so a
    reader never sees a half-written mesh. Meshes listed in an older sidecar but not in the new one
    are removed; other files (a README) stay."""
    out.mkdir(parents=True, exist_ok=True)
    old = out / SIDECAR
    stale: set[str] = set()
    if old.is_file():
        try:
            stale = {e.get("file", "") for e in tomllib.loads(old.read_text()).values() if isinstance(e, dict)}
        except (tomllib.TOMLDecodeError, UnicodeDecodeError):
            stale = set()
    for name in sorted(files, key=lambda n: (n == SIDECAR, n)):
        write_bytes(out / name, files[name])
    for name in sorted(stale - set(files)):
        if name and "/" not in name and (out / name).is_file():
            (out / name).unlink()


def car_files(count: int, seed: int, types: list[str], command: str) -> dict[str, bytes]:
    """{file name: bytes} for `count` cars cycling through `types` plus their sidecar. Car i is
    `make_car(types[i % len(types)], seed=[seed, i])`; named by type when each type appears once."""
    from rimr.simulator.scene.cars import DEFAULT_MATERIAL, PART_MATERIALS, glb_bytes, make_car

    files, entries, notes = {}, {}, {}
    for i in range(count):
        car_type = types[i % len(types)]
        name = car_type if count <= len(types) else f"{car_type}_{i:04d}"
        scene = make_car(car_type, seed=[seed, i])
        files[f"{name}.glb"] = glb_bytes(scene)
        s = scene.metadata["rimr_car"]
        notes[name] = (f"{s['length_m']:.3f} x {s['width_m']:.3f} x {s['height_m']:.3f} m, wheelbase "
                       f"{s['wheelbase_m']:.3f} m, wheels r {s['wheel_radius_m']:.3f} m")
        entries[name] = {"file": f"{name}.glb", "category": car_type, "scale_to_m": 1.0, "up": "z",
                         "forward": "x", "material": DEFAULT_MATERIAL, "materials": dict(PART_MATERIALS)}
    header = (f"Procedural cars made by rimr's own generator (simulator/scene/cars.py) with\n  {command}\n"
              "Car frame: x forward, y left, z up, centred in x/y, wheels on z = 0; part names say the material.")
    files[SIDECAR] = sidecar_text(header, entries, notes).encode()
    return files


def lbox_files(command: str) -> dict[str, bytes]:
    from rimr.simulator.scene.cars import glb_bytes
    from rimr.simulator.scene.lbox import LBOX_MATERIAL, make_lbox

    entry = {"file": "lbox.glb", "category": "lbox", "scale_to_m": 1.0, "up": "z", "forward": "x",
             "material": LBOX_MATERIAL}
    header = (f"The 3DRIMR L-shaped box (0.95 x 0.73 x 0.59 m, cardboard) made by simulator/scene/lbox.py with\n"
              f"  {command}")
    return {"lbox.glb": glb_bytes(make_lbox()), SIDECAR: sidecar_text(header, {"lbox": entry}).encode()}


@click.group("assets")
def assets() -> None:
    """Make the project's procedural meshes (cars, the L-box) with a meshes.toml sidecar."""


@assets.command("cars")
@click.option("--count", type=POSITIVE_INT, default=8, show_default=True, help="number of cars")
@click.option("--seed", type=NON_NEGATIVE_INT, default=0, show_default=True, help="random seed (car i uses [seed, i])")
@click.option("--out", "out", type=click.Path(path_type=Path), required=True, help="output folder")
@click.option("--types", "types_", default=None,
              help="comma-separated car types to cycle through (default: all eight)")
@click.option("--overwrite", is_flag=True, help="replace the meshes in a non-empty folder")
def cars_command(count: int, seed: int, out: Path, types_: str | None, overwrite: bool) -> None:
    """Write COUNT procedural cars (cycling through the types) and their sidecar to OUT."""
    from rimr.simulator.scene.cars import car_types

    known = car_types()
    types = known if types_ is None else [t.strip() for t in types_.split(",") if t.strip()]
    bad = [t for t in types if t not in known]
    if bad or not types:
        raise RimrError(f"--types: unknown car type(s) {', '.join(bad) or '(none given)'} "
                        f"(known: {', '.join(known)})")
    _check_out(out, overwrite)
    cmd = f"rimr-sim assets cars --count {count} --seed {seed}" + ("" if types_ is None else f" --types {','.join(types)}")
    files = car_files(count, seed, types, cmd)
    write_files(out, files)
    click.echo(f"wrote {count} cars and {SIDECAR} to {out} ({sum(map(len, files.values())) / 1e6:.2f} MB)")


@assets.command("lbox")
@click.option("--out", "out", type=click.Path(path_type=Path), required=True, help="output folder")
@click.option("--overwrite", is_flag=True, help="replace the mesh in a non-empty folder")
def lbox_command(out: Path, overwrite: bool) -> None:
    """Write the L-shaped box (lbox.glb) and its sidecar to OUT."""
    _check_out(out, overwrite)
    files = lbox_files("rimr-sim assets lbox")
    write_files(out, files)
    click.echo(f"wrote lbox.glb and {SIDECAR} to {out}")
