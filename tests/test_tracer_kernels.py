"""The tracer's compiled kernels (simulator/trace/shading.py) against its numpy reference
(simulator/trace/tracer_numpy.py): same paths, same provenance, amplitudes equal to rounding."""
import math

import numpy as np
import pytest

import rimr.simulator.trace.tracer as tracer
from rimr.simulator.trace.backends import get_backend
from rimr.simulator.trace.backends.mitsuba import mitsuba_unavailable_reason
from rimr.simulator.geometry import look_at
from rimr.simulator.radar.rig import load_rig
from rimr.simulator.scene.scene import Scene, SceneObject, box_part, make_ground
from rimr.simulator.trace import shading
from rimr.simulator.trace.tracer import TraceSettings, speckle_phase, trace_paths

RIG = load_rig("iwr6843isk")
#: off the 5 mm speckle grid: a surface lying exactly on a cell boundary (a ground at z = 0) gets
#: a phase that depends on the last bit of the hit point, which the two implementations round apart
SHIFT = np.array([0.00123, -0.00234, 0.00171])


def _scene(speckle_seed=5):
    pose = np.eye(4)
    pose[:3, 3] = SHIFT
    ground = make_ground(1000, "asphalt", (24, 24))
    ground = SceneObject(ground.object_id, ground.name, ground.parts, pose, role="ground")
    car = SceneObject(0, "car", (box_part("body", (4.0, 1.8, 1.0), "metal", (0, 0, 0.8)),
                                 box_part("glass", (2.0, 1.6, 0.5), "glass", (-0.3, 0, 1.55)),
                                 box_part("tyre", (0.6, 0.25, 0.6), "rubber", (1.3, 0.95, 0.3))),
                      pose @ _yaw(25.0))
    return Scene((car, ground), speckle_seed=speckle_seed)


def _yaw(deg):
    t = math.radians(deg)
    out = np.eye(4)
    out[:2, :2] = [[math.cos(t), -math.sin(t)], [math.sin(t), math.cos(t)]]
    return out


POSE = look_at([5.5, 0.7, 1.25], [0, 0, 0.8])
SETTINGS = TraceSettings(angular_step_deg=0.4, az_fov_deg=(-35, 35), el_fov_deg=(-35, 20), max_bounces=3)


def _both(scene, settings, backend, monkeypatch):
    fast = trace_paths(scene, RIG, POSE, settings, backend=backend)
    monkeypatch.setattr(tracer, "_FORCE_NUMPY", True)
    ref = trace_paths(scene, RIG, POSE, settings, backend=backend)
    monkeypatch.setattr(tracer, "_FORCE_NUMPY", False)
    return fast, ref


def _assert_same(fast, ref):
    assert len(ref) > 1000 and set(np.unique(ref.bounces)) == {1, 2, 3}
    assert len(fast) == len(ref)
    for field in ("object_id", "triangle_id", "bounces"):
        assert np.array_equal(getattr(fast, field), getattr(ref, field)), field
    for field in ("first_m", "last_m", "interior_m"):
        assert np.max(np.abs(getattr(fast, field) - getattr(ref, field))) < 1e-9, field
    scale = np.abs(ref.amplitude).max()
    assert np.max(np.abs(fast.amplitude - ref.amplitude)) < 1e-9 * scale
    p_fast, p_ref = (float(np.sum(np.abs(p.amplitude) ** 2)) for p in (fast, ref))
    assert abs(p_fast / p_ref - 1) < 1e-9


@pytest.mark.parametrize("floor_db", [-60.0, None])
def test_compiled_tracer_gives_the_numpy_reference_paths(monkeypatch, floor_db):
    scene = _scene()
    caster = get_backend("embree").build(scene)
    fast, ref = _both(scene, TraceSettings(**{**SETTINGS.__dict__, "power_floor_db": floor_db}), caster, monkeypatch)
    _assert_same(fast, ref)


@pytest.mark.skipif(mitsuba_unavailable_reason() is not None, reason=f"Mitsuba cannot run here: "
                    f"{mitsuba_unavailable_reason()}")
def test_compiled_tracer_gives_the_numpy_reference_paths_with_mitsuba(monkeypatch):
    scene = _scene()
    fast, ref = _both(scene, SETTINGS, get_backend("mitsuba").build(scene), monkeypatch)
    _assert_same(fast, ref)


def test_chunk_size_does_not_change_the_bytes(monkeypatch):
    scene = _scene()
    caster = get_backend("embree").build(scene)
    runs = []
    for min_rays, per_thread in ((4096, 4), (1000, 7), (1 << 20, 1)):
        monkeypatch.setattr(tracer, "MIN_CHUNK_RAYS", min_rays)
        monkeypatch.setattr(tracer, "CHUNKS_PER_THREAD", per_thread)
        runs.append(trace_paths(scene, RIG, POSE, SETTINGS, backend=caster))
    for other in runs[1:]:
        for field in ("first_m", "last_m", "interior_m", "amplitude", "object_id", "triangle_id", "bounces"):
            assert getattr(runs[0], field).tobytes() == getattr(other, field).tobytes(), field


def test_speckle_hash_and_phase_match_the_numpy_definition():
    rng = np.random.default_rng(3)
    n = 2000
    obj = rng.integers(0, 2000, n).astype(np.int32)
    tri = rng.integers(0, 10 ** 6, n)
    cells = rng.integers(-10 ** 6, 10 ** 6, (n, 3))
    ref = speckle_phase(12345, obj, tri, cells)
    for i in range(n):
        h = shading.speckle_hash(np.uint64(12345), obj[i], tri[i], *(np.int64(c) for c in cells[i]))
        assert float(h) * (2 * math.pi / 2 ** 53) == ref[i]
        c, s = shading.cos_sin_turns(h)
        assert abs(c - math.cos(ref[i])) < 2e-15 and abs(s - math.sin(ref[i])) < 2e-15
    # quarter-turn boundaries
    for h in (0, 1, 2 ** 51 - 1, 2 ** 51, 2 ** 52, 3 * 2 ** 51, 2 ** 53 - 1):
        phase = h * (2 * math.pi / 2 ** 53)
        c, s = shading.cos_sin_turns(np.uint64(h))
        assert abs(c - math.cos(phase)) < 2e-15 and abs(s - math.sin(phase)) < 2e-15


def test_compiled_fan_and_gains_match_numpy(monkeypatch):
    from rimr.simulator.trace import fan
    settings = TraceSettings(angular_step_deg=1.0, seed=7)
    antenna = RIG.antenna
    dirs, omega, gain = fan.ray_fan_and_gain(settings, antenna, threads=2)
    assert fan.compiled_gain(antenna) is not None  # the compiled gain is in use for the rig's pattern
    assert np.allclose(gain, antenna.relative_gain(dirs), rtol=1e-12, atol=0)
    monkeypatch.setattr(fan, "_shading", None)  # the numpy construction
    fan._fan.cache_clear()
    ref_dirs, ref_omega, ref_gain = fan.ray_fan_and_gain(settings, antenna)
    fan._fan.cache_clear()
    assert np.max(np.abs(dirs - ref_dirs)) < 1e-15 and np.array_equal(omega, ref_omega)
    assert np.array_equal(ref_gain, antenna.relative_gain(ref_dirs))


def test_fan_cache_keys_on_the_seed_only_with_jitter():
    from rimr.simulator.trace import fan
    a = fan.ray_fan_and_gain(TraceSettings(angular_step_deg=1.0, seed=1), RIG.antenna)
    b = fan.ray_fan_and_gain(TraceSettings(angular_step_deg=1.0, seed=2), RIG.antenna)
    assert not np.array_equal(a[0], b[0]) and a[1] is b[1]  # new directions, shared solid angles
    c = fan.ray_fan_and_gain(TraceSettings(angular_step_deg=1.0, seed=1, jitter=False), RIG.antenna)
    d = fan.ray_fan_and_gain(TraceSettings(angular_step_deg=1.0, seed=2, jitter=False), RIG.antenna)
    assert c[0] is d[0] and c[2] is d[2]  # one cached fan for every seed


def test_without_numba_the_tracer_does_not_import():
    """No silent numpy fallback: a missing numba stops the import with a message that says so."""
    import subprocess
    import sys
    code = ("import sys; sys.modules['numba'] = None\n"
            "try:\n    import rimr.simulator.trace.tracer\nexcept ImportError as exc:\n    print(exc)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert "compiled kernels cannot be imported" in out.stdout and "pip install numba" in out.stdout
