"""The known answers of tests/test_scattering.py as a table of measured deviations (docs/physics.md).

The tests assert tolerances; this prints what each case actually gives at every preset, with the same
scenes and the same independent references (it imports the test module's scene builders and
tests/po_reference.py).

    python benchmarks/known_answers.py
"""
from __future__ import annotations

import itertools
import math
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

import po_reference as ref  # noqa: E402
import test_scattering as T  # noqa: E402
from rimr.simulator.radar.targets import PointTarget, point_targets  # noqa: E402
from rimr.simulator.scene.scene import Scene  # noqa: E402
from rimr.simulator.trace.tracer import trace_paths  # noqa: E402


def _point(r, rcs):
    return T.peak(point_targets([PointTarget(r, 0.0, 0.0, rcs)], T.RIG))


def _traced(objs, preset, **kw):
    return T.peak(trace_paths(Scene(tuple(objs)), T.RIG, T.POSE, T.settings(preset, **kw)))


def rows():
    lam = T.LAM
    want = T.peak(ref.plate_paths(T.RIG, T.POSE, T.plate_corners(5.0, 0.5), n=500))
    yield "plate 0.5 m at 5 m vs near-field PO", [T.db(_traced([T.plate(5.0, 0.5)], p), want) for p in T.PRESETS]
    want = _point(5.0, 4 * math.pi * 0.05 ** 4 / lam ** 2)
    yield "plate 5 cm at 5 m vs 4 pi A^2 / lambda^2", [T.db(_traced([T.plate(5.0, 0.05)], p), want) for p in T.PRESETS]
    for yaw in (5.0, 12.0, 20.0):
        want = T.peak(ref.plate_paths(T.RIG, T.POSE, T.plate_corners(5.0, 0.5, yaw), n=700))
        yield f"plate turned {yaw:.0f} deg vs PO (edges off)", [
            T.db(_traced([T.plate(5.0, 0.5, yaw)], p), want) for p in T.PRESETS]
        yield f"plate turned {yaw:.0f} deg, edges on, vs PO", [
            T.db(_traced([T.plate(5.0, 0.5, yaw)], p, edges=True), want) for p in T.PRESETS]
    for a in (0.1, 0.2, 0.3):
        import trimesh
        from rimr.simulator.scene.meshio import Part
        from rimr.simulator.scene.scene import SceneObject
        mesh = trimesh.creation.icosphere(subdivisions=6, radius=a)
        pose = np.eye(4)
        pose[:3, 3] = [5.0, 0.0, 1.0]
        obj = SceneObject(0, "sphere", (Part("sphere", np.asarray(mesh.vertices), np.asarray(mesh.faces), "metal"),),
                          pose)
        want = _point(5.0 - a, ref.sphere_rcs(a, 5.0 - a))
        yield f"sphere a = {a} m vs pi a^2", [T.db(_traced([obj], p, fov=10.0), want) for p in T.PRESETS]
    for a in (0.02, 0.05, 0.1):
        want = _point(5.0, 12 * math.pi * a ** 4 / lam ** 2)
        yield f"trihedral {a * 100:.0f} cm vs 12 pi a^4 / lambda^2", [
            T.db(_traced([T.trihedral(5.0, a)], p, fov=8.0), want) for p in T.PRESETS]
    want = _point(5.0, 8 * math.pi * 0.05 ** 4 / lam ** 2)
    yield "dihedral 5 cm vs 8 pi a^2 b^2 / lambda^2", [
        T.db(_traced([T.dihedral(5.0, 0.05)], p, fov=8.0), want) for p in T.PRESETS]
    for kind, a in (("trihedral", 0.2), ("trihedral", 0.3), ("dihedral", 0.3)):
        obj = T.trihedral(5.0, a) if kind == "trihedral" else T.dihedral(5.0, a)
        order = 3 if kind == "trihedral" else 2
        want = T.peak(ref.corner_paths(T.RIG, T.POSE, T.world_faces(obj), order, n=600))
        got = []
        for p in T.PRESETS:
            paths = trace_paths(Scene((obj,)), T.RIG, T.POSE, T.settings(p, fov=8.0))
            got.append(T.db(T.peak(paths.select(paths.bounces == order)), want))
        yield f"{kind} {a * 100:.0f} cm vs near-field image-theory PO", got


def ground_rows():
    from rimr.simulator.geometry import look_at
    from rimr.simulator.radar.rig import load_rig
    from rimr.simulator.scene.materials import get_material
    from rimr.simulator.scene.scene import make_ground
    from rimr.simulator.trace.tracer import trace_settings
    asphalt = get_material("asphalt")
    pose = look_at([0, 0, 1.25], [10, 0, 1.25])
    for d in (3.0, 5.0):
        corners, wall = T.wall_on_ground(d)
        got, want = {}, {}
        for pol, name in ((90.0, "V"), (0.0, "H")):
            rig = load_rig("iwr6843isk", overrides={"antenna": {"polarization_deg": pol}})
            freq = rig.chirp.start_freq_hz + 0.5 * rig.chirp.bandwidth_hz
            want[name] = T.peak(ref.corner_paths(rig, pose, [corners], 2, n=500,
                                                 ground=(asphalt.complex_permittivity(freq), asphalt.rms_height_m)), rig)
            got[name] = []
            for p in T.PRESETS:
                st = trace_settings(p, edges=False, diffuse=False, az_fov_deg=(-20, 20), el_fov_deg=(-30, 10))
                paths = trace_paths(Scene((wall, make_ground(1000, "asphalt", (30, 30), (5, 0)))), rig, pose, st)
                got[name].append(T.peak(paths.select(paths.bounces == 2), rig))
            yield f"plate on asphalt at {d:.0f} m, {name}, vs image theory", [T.db(g, want[name]) for g in got[name]]
        yield (f"plate on asphalt at {d:.0f} m: V below H (image theory {T.db(want['H'], want['V']):.1f} dB)",
               [T.db(h, v) for h, v in zip(got["H"], got["V"])])


def main() -> None:
    print("| case | draft [dB] | default [dB] | high [dB] | time [s] |")
    print("|---|---|---|---|---|")
    t0 = time.perf_counter()
    for name, vals in itertools.chain(rows(), ground_rows()):
        t1 = time.perf_counter()
        print(f"| {name} | " + " | ".join(f"{v:+.2f}" for v in vals) + f" | {t1 - t0:.1f} |", flush=True)
        t0 = t1


if __name__ == "__main__":
    main()
