"""rimr-sim meshes: check mesh files before generating anything.

Per mesh: the import settings and where each came from, the loaded size in metres, every part with
its material (and which rule chose it) and whether it is interior, the share of the surface that is
ground truth, and the verdict of every check, for all meshes at once (a failed mesh does not stop
the others). The exit status is 2 when any mesh fails a check.
"""
from __future__ import annotations

from pathlib import Path

import click
import numpy as np

from rimr.simulator.errors import RimrError

from .common import mesh_override_options

#: GT candidates drawn to measure a mesh's outer-surface share
_SHARE_SAMPLES = 4000


def _surface_share(asset) -> str:
    """How much of the area is outer surface (ground truth) and how much is interior."""
    from rimr.simulator import camera
    from rimr.simulator.scene.scene import Scene, SceneObject

    total = sum(p.area_m2 for p in asset.parts)
    inside = sum(p.area_m2 for p in asset.parts if p.interior)
    if inside >= total:
        return f"surface {total:.2f} m^2, all of it in interior parts: no ground truth"
    obj = camera.outer_object(SceneObject.from_asset(asset, 0, np.eye(4)))
    candidates = camera.sample_surface(camera.object_mesh(obj), _SHARE_SAMPLES, np.random.default_rng(0))
    share = float(camera.reachable_from_outside(candidates, camera.depth_caster(Scene((obj,)))).mean())
    return (f"surface {total:.2f} m^2: ground truth on {100 * share * (total - inside) / total:.0f} % (outer "
            f"surface), interior parts {inside:.2f} m^2, enclosed {100 * (1 - share) * (total - inside) / total:.0f} %")


def mesh_report(path: Path, scenario, overrides: dict) -> tuple[list[str], list[str]]:
    """(lines of the report, names of the failed checks) of one mesh file."""
    from rimr.simulator.scene import meshio
    from rimr.simulator.scene.scenarios import part_material

    try:
        o = meshio.mesh_options(path, **overrides)
    except RimrError as exc:
        return [f"{path}", f"  cannot use its settings: {exc}"], ["settings"]
    cls = meshio.size_class(o.category)
    lines = [f"{path} [{o.name}]: category {o.category} (size class {cls})",
             "  import: " + ", ".join(f"{key} {getattr(o, key)} ({o.sources[key]})"
                                      for key in ("scale_to_m", "up", "forward"))]
    try:
        asset = meshio.build_asset(meshio.read_parts(path), o, source=str(path), check=False)
    except RimrError as exc:
        return lines + [f"  cannot load: {exc}"], ["load"]
    length, width, height = asset.extents_m
    triangles = sum(len(p.faces) for p in asset.parts)
    lines.append(f"  loaded: L x W x H {length:.2f} x {width:.2f} x {height:.2f} m, {len(asset.parts)} parts, "
                 f"{triangles} triangles")
    lines.append(f"  parts ({scenario.name} scenario materials):")
    width_name = max(len(p.name) for p in asset.parts)
    for part in asset.parts:
        material, why = part_material(scenario, part)
        other = f"  also named {', '.join(part.aliases)}" if part.aliases else ""
        inside = "  INTERIOR (radar only, no ground truth)" if part.interior else ""
        lines.append(f"    {part.name:{width_name}s}  {material:10s} ({why}), {len(part.faces)} triangles"
                     f"{inside}{other}")
    lines.append(f"  {_surface_share(asset)}")
    failed = []
    for verdict in meshio.mesh_checks(asset):
        lines.append(f"  check {verdict.check}: {verdict.level}: {verdict.message}")
        if verdict.level == "error":
            failed.append(verdict.check)
    return lines, failed


@click.command("meshes")
@click.argument("paths", nargs=-1, required=True, type=click.Path(path_type=Path))
@click.option("--scenario", default="cars", show_default=True,
              help="Scenario whose part rules name the materials the sidecar leaves open.")
@mesh_override_options
def meshes_command(paths, scenario, category, scale_to_m, up, forward) -> None:
    """Check mesh files or folders before generating: size, axes, parts, materials, ground truth.

    Every mesh is reported, each check with its verdict; the exit status is 2 if any mesh fails.
    """
    from rimr.simulator.scene import meshio
    from rimr.simulator.scene.scenarios import load_scenario

    scen = load_scenario(scenario)
    overrides = {"category": category, "scale_to_m": scale_to_m, "up": up, "forward": forward}
    files = meshio.mesh_files(paths)
    failed = []
    for path in files:
        lines, bad = mesh_report(path, scen, overrides)
        click.echo("\n".join(lines) + "\n")
        if bad:
            failed.append(f"{path.name} ({', '.join(bad)})")
    click.echo(f"{len(files)} mesh{'es' if len(files) != 1 else ''}: {len(files) - len(failed)} pass every check, "
               f"{len(failed)} fail")
    if failed:
        raise RimrError(f"{len(failed)} of {len(files)} meshes fail a check: {'; '.join(failed)}")
