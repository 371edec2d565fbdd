"""Realism report of the radar model on car meshes (docs/results/physics.md).

For every mesh (orientation 0 of the `cars` scenario, rig 3drimr-2snap, all four views):
- the share of cube energy that the single-bounce, multipath and diffraction paths hold alone
  (default preset);
- whether the brightest cube cell comes from a crease: the paths with two or more scattering points
  whose first and last points lie under 3 cm apart draw more at that cell than all other paths;
- the glint-to-ground contrast at every preset: the cube's peak over the mean cell power of the
  same view with the car taken away, within +-2.5 m of the car's range.

Runs against this checkout's rimr, and also against rimr 0.1 (d0c148a, the power-lobe model) so
that the same file gives the "before" figures. Results go line by line to OUT/results.jsonl; a
rerun skips what is there, so an interrupted run resumes. `--report` prints the tables and draws
the front / side pictures.

    python benchmarks/realism.py run --out data/realism/after assets/cars ../shared/meshes/cars
    python benchmarks/realism.py report data/realism/after [data/realism/before] --img docs/results/img
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

try:  # rimr >= 0.2
    from rimr.simulator.radar.rig import load_rig
    from rimr.simulator.radar.signal import synthesize_if
    from rimr.simulator.scene.meshio import list_meshes, load_mesh
    from rimr.simulator.scene.scenarios import build_scene, load_scenario
    from rimr.simulator.scene.scene import Scene
    from rimr.simulator.trace.backends import get_backend
    from rimr.simulator.trace.tracer import trace_paths, trace_settings
    from rimr.dataset.parts import part_masks
    MODEL = "sbr-po"
except ImportError:  # rimr 0.1
    from rimr.simulator.rig import load_rig
    from rimr.simulator.signal import synthesize_if
    from rimr.simulator.meshio import list_meshes, load_mesh
    from rimr.simulator.scenarios import build_scene, load_scenario
    from rimr.simulator.scene import Scene
    from rimr.simulator.backends import get_backend
    from rimr.simulator.tracer import trace_paths, trace_settings
    MODEL = "power-lobe"

    def part_masks(paths):  # rimr 0.1 had no edge terms
        single = paths.bounces == 1
        return {"single": single, "multi": ~single, "diffraction": np.zeros_like(single)}

from rimr.dataset import processing

PRESETS = ("draft", "default", "high")
SEED = 7
CREASE_M = 0.03
WINDOW_M = 2.5
PICTURE_M = 3.5  # the az-range pictures span a long pickup's front at 2.2 m (car centre at 5.15 m)


def _cube(paths, rig) -> np.ndarray:
    return processing.radar_cube(synthesize_if(paths, rig), rig).astype(np.float64)


def _aspect(scene, pose) -> str:
    """front / rear / left / right: which side of the car the radar looks at."""
    target = scene.by_id(scene.target_ids[0])
    fwd = target.pose[:3, 0]
    to_radar = pose[:3, 3] - target.pose[:3, 3]
    to_radar[2] = 0.0
    to_radar /= np.linalg.norm(to_radar)
    c, s = float(fwd @ to_radar), float(np.cross(fwd, to_radar)[2])
    if abs(c) >= abs(s):
        return "front" if c > 0 else "rear"
    return "left" if s > 0 else "right"


def _view_metrics(scene, ground, rig, pose, preset, caster, gcaster, with_parts) -> tuple[dict, dict]:
    st = trace_settings(preset)
    t0 = time.perf_counter()
    paths = trace_paths(scene, rig, pose, st, backend=caster)
    t_trace = time.perf_counter() - t0
    gpaths = trace_paths(ground, rig, pose, st, backend=gcaster)
    cube = _cube(paths, rig)
    gcube = _cube(gpaths, rig)
    rng = processing.range_axis_m(rig)
    target = scene.by_id(scene.target_ids[0])
    r_car = float(np.linalg.norm(pose[:3, 3] - target.pose[:3, 3]))
    win = np.abs(rng - r_car) <= WINDOW_M
    peak = float(cube.max())
    clutter = float(np.mean(gcube[:, :, win] ** 2))
    out = {"preset": preset, "paths": int(len(paths)), "trace_s": round(t_trace, 3), "range_m": r_car,
           "glint_db": 20 * np.log10(peak), "ground_db": 10 * np.log10(clutter),
           "contrast_db": 20 * np.log10(peak) - 10 * np.log10(clutter)}
    maps = {}
    if with_parts:
        masks = part_masks(paths)
        parts = {k: _cube(paths.select(m), rig) for k, m in masks.items()}
        energy = float(np.sum(cube ** 2))
        out["shares"] = {k: float(np.sum(c ** 2)) / energy for k, c in parts.items()}
        gap = np.linalg.norm(paths.first_m - paths.last_m, axis=1)
        crease = (paths.bounces >= 2) & (gap < CREASE_M)
        cell = np.unravel_index(int(np.argmax(cube)), cube.shape)
        c_in = _cube(paths.select(crease), rig)[cell] if crease.any() else 0.0
        c_out = _cube(paths.select(~crease), rig)[cell]
        out["crease_leads"] = bool(c_in > c_out)
        out["crease_over_rest_db"] = float(20 * np.log10(max(c_in, 1e-30) / max(c_out, 1e-30)))
        # best single-bounce return against the brightest cell
        out["single_peak_db"] = float(20 * np.log10(max(parts["single"].max(), 1e-30) / peak))
        maps = {"front": cube.max(axis=2), "top": cube.max(axis=1),
                **{f"{k}_front": c.max(axis=2) for k, c in parts.items()}}
    return out, maps


def run(out: Path, mesh_paths: list[str], presets: tuple[str, ...]) -> None:
    out.mkdir(parents=True, exist_ok=True)
    log = out / "results.jsonl"
    done = set()
    if log.exists():
        for line in log.read_text().splitlines():
            r = json.loads(line)
            done.add((r["mesh"], r["view"], r["preset"]))
    rig = load_rig("3drimr-2snap")
    backend = get_backend("embree")
    files = [f for p in mesh_paths for f in (list_meshes(p) if Path(p).is_dir() else [Path(p)])]
    for path in files:
        asset = load_mesh(path)
        key = f"{Path(path).resolve().parent.parent.name}/{Path(path).resolve().parent.name}/{asset.name}"
        todo = [(v, p) for v in range(rig.views.count) for p in presets if (key, v, p) not in done]
        if not todo:
            continue
        scene, _ = build_scene(load_scenario("cars"), asset, SEED, rig, orientation=0)
        ground = Scene(tuple(o for o in scene.objects if o.role == "ground"), speckle_seed=scene.speckle_seed)
        caster, gcaster = backend.build(scene), backend.build(ground)
        poses = rig.views.poses()
        for v, preset in todo:
            rec, maps = _view_metrics(scene, ground, rig, poses[v], preset, caster, gcaster, preset == "default")
            rec.update({"mesh": key, "view": v, "aspect": _aspect(scene, poses[v]), "model": MODEL,
                        "triangles": int(sum(len(p.faces) for p in asset.parts))})
            if maps:
                np.savez_compressed(out / f"{key.replace('/', '__')}-view{v}.npz", **maps)
            with log.open("a") as f:
                f.write(json.dumps(rec) + "\n")
            print(f"{key} view {v} ({rec['aspect']}) {preset}: contrast {rec['contrast_db']:.1f} dB, "
                  f"{rec['paths']} paths, trace {rec['trace_s']:.1f} s", flush=True)


def _load(folder: Path) -> list[dict]:
    return [json.loads(x) for x in (folder / "results.jsonl").read_text().splitlines()]


def report(folders: list[Path], img: Path | None) -> None:
    for folder in folders:
        rows = _load(folder)
        model = rows[0]["model"]
        print(f"\n## {folder} ({model})")
        meshes = sorted({r["mesh"] for r in rows})
        by = {(r["mesh"], r["view"], r["preset"]): r for r in rows}
        print("| mesh | single | multi | diffraction | crease leads (views) | contrast draft / default / high [dB] "
              "| spread [dB] |")
        print("|---|---|---|---|---|---|---|")
        spreads, leads, n_views = [], 0, 0
        for m in meshes:
            views = sorted({r["view"] for r in rows if r["mesh"] == m})
            d = [by[(m, v, "default")] for v in views if (m, v, "default") in by]
            sh = {k: np.mean([x["shares"][k] for x in d]) for k in ("single", "multi", "diffraction")}
            lead = sum(x["crease_leads"] for x in d)
            leads, n_views = leads + lead, n_views + len(d)
            c = {p: [by[(m, v, p)]["contrast_db"] for v in views if (m, v, p) in by] for p in PRESETS}
            spread = [max(by[(m, v, p)]["contrast_db"] for p in PRESETS) -
                      min(by[(m, v, p)]["contrast_db"] for p in PRESETS)
                      for v in views if all((m, v, p) in by for p in PRESETS)]
            spreads += spread
            cs = " / ".join(f"{np.mean(c[p]):.1f}" if c[p] else "-" for p in PRESETS)
            print(f"| {m} | {sh['single']:.0%} | {sh['multi']:.0%} | {sh['diffraction']:.0%} | {lead} of {len(d)} "
                  f"| {cs} | {max(spread) if spread else float('nan'):.1f} |")
        if spreads:
            print(f"\nbrightest cell from a crease < 3 cm: {leads} of {n_views} views; contrast spread over presets "
                  f"per view: median {np.median(spreads):.2f} dB, max {np.max(spreads):.2f} dB")
        t = {p: np.mean([r["trace_s"] for r in rows if r["preset"] == p]) for p in PRESETS
             if any(r["preset"] == p for r in rows)}
        print("mean trace time per view: " + ", ".join(f"{p} {v:.1f} s" for p, v in t.items()))
        if img is not None:
            _pictures(folder, rows, img / f"physics-{model}.png")


def _pictures(folder: Path, rows: list[dict], png: Path) -> None:
    from matplotlib.figure import Figure
    rig = load_rig("3drimr-2snap")
    u, w = processing.azimuth_sines(rig), processing.elevation_sines(rig)
    az, el = np.degrees(np.arcsin(np.clip(u, -1, 1))), np.degrees(np.arcsin(np.clip(w, -1, 1)))
    rng = processing.range_axis_m(rig)
    meshes = sorted({r["mesh"] for r in rows})
    pick = {}
    for r in rows:
        if r["preset"] == "default" and r["aspect"] in ("front", "left", "right") and \
                (r["mesh"], "side" if r["aspect"] != "front" else "front") not in pick:
            pick[(r["mesh"], "side" if r["aspect"] != "front" else "front")] = r["view"]
    fig = Figure(figsize=(16, 2.3 * len(meshes)), layout="constrained")
    grid = fig.add_gridspec(len(meshes), 4)
    for i, m in enumerate(meshes):
        for j, aspect in enumerate(("front", "side")):
            if (m, aspect) not in pick:
                continue
            maps = np.load(folder / f"{m.replace('/', '__')}-view{pick[(m, aspect)]}.npz")
            peak = maps["front"].max()
            for k, (name, x, y) in enumerate((("front", az, el), ("top", az, rng))):
                ax = fig.add_subplot(grid[i, 2 * j + k])
                db = np.maximum(20 * np.log10(np.maximum(maps[name], 1e-30) / peak), -40)
                ax.pcolormesh(x, y, db.T, shading="nearest", cmap="magma", vmin=-40, vmax=0)
                if name == "top":
                    r0 = next(r["range_m"] for r in rows if r["mesh"] == m and r["view"] == pick[(m, aspect)])
                    ax.set_ylim(r0 - PICTURE_M, r0 + PICTURE_M)
                ax.set_title(f"{m} {aspect}: {'az-el' if name == 'front' else 'az-range'}", fontsize=8)
                ax.tick_params(labelsize=6)
    png.parent.mkdir(parents=True, exist_ok=True)
    import io
    from PIL import Image
    buf = io.BytesIO()
    fig.savefig(buf, dpi=55)
    Image.open(buf).convert("RGB").quantize(96).save(png, optimize=True)  # a palette keeps it small
    print(f"wrote {png}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("run")
    r.add_argument("meshes", nargs="+")
    r.add_argument("--out", type=Path, required=True)
    r.add_argument("--presets", default=",".join(PRESETS))
    p = sub.add_parser("report")
    p.add_argument("folders", nargs="+", type=Path)
    p.add_argument("--img", type=Path)
    a = ap.parse_args()
    if a.cmd == "run":
        run(a.out, a.meshes, tuple(a.presets.split(",")))
    else:
        report(a.folders, a.img)


if __name__ == "__main__":
    main()
