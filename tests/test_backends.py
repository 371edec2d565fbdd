"""Ray-cast backends: one interface, same answers (Embree vs Mitsuba within 1e-4 m)."""
from pathlib import Path

import numpy as np
import pytest

from rimr.simulator.trace.backends import RayCaster, get_backend, resolve_caster
from rimr.simulator.trace.backends.embree import EmbreeBackend
from rimr.simulator.trace.backends.mitsuba import mitsuba_unavailable_reason
from rimr.simulator.errors import RimrError
from rimr.simulator.geometry import yaw_pose
from rimr.simulator.scene.scene import Scene, SceneObject, box_part, make_ground

CARS = Path(__file__).resolve().parents[1] / "assets" / "cars"


def _scene() -> Scene:
    """The project's SUV (multi-part, curved, open seams) on the ground."""
    from rimr.simulator.scene.meshio import load_mesh
    car = SceneObject.from_asset(load_mesh(CARS / "suv.glb"), 0, yaw_pose(0.4))
    return Scene((car, make_ground(1000, "asphalt", (20, 20))))


def _rays(n=20000, seed=0):
    rng = np.random.default_rng(seed)
    origins = np.tile([5.0, 0.5, 1.25], (n, 1)) + rng.normal(0, 0.05, (n, 3))
    d = np.column_stack([-np.ones(n), rng.uniform(-0.6, 0.6, n), rng.uniform(-0.5, 0.2, n)])
    return origins, d / np.linalg.norm(d, axis=1, keepdims=True)


def test_embree_hits_and_provenance_on_a_known_box():
    box = SceneObject(7, "box", (box_part("b", (1.0, 1.0, 1.0), "metal"),))
    caster = get_backend("embree").build(Scene((box,)))
    origins = np.array([[-3.0, 0.1, 0.2], [-3.0, 5.0, 0.0], [0.0, 0.0, 4.0]])
    dirs = np.array([[1.0, 0, 0], [1.0, 0, 0], [0, 0, -1.0]])
    hits = caster.intersect(origins, dirs)
    assert np.allclose(hits.t[[0, 2]], [2.5, 3.5], atol=1e-5) and np.isinf(hits.t[1])
    assert list(hits.object_id) == [7, -1, 7] and hits.local_triangle[1] == -1
    assert np.allclose(np.abs(hits.normal[0]), [1, 0, 0]) and np.allclose(np.abs(hits.normal[2]), [0, 0, 1])
    blocked = caster.occluded(origins, dirs, np.array([2.4, 10.0, 3.6]))
    assert list(blocked) == [False, False, True]


def test_embree_threads_give_identical_results():
    scene = _scene()
    o, d = _rays(40000)
    one = EmbreeBackend(threads=1).build(scene).intersect(o, d)
    two = EmbreeBackend(threads=2).build(scene).intersect(o, d)
    assert np.array_equal(one.triangle, two.triangle) and np.array_equal(one.t, two.t)


def test_backend_registry():
    with pytest.raises(KeyError, match="embree"):
        get_backend("optix")
    assert get_backend("embree").name == "embree"
    from rimr.simulator.trace.backends.mitsuba import gpu_available
    assert get_backend("auto").name == ("mitsuba" if gpu_available() else "embree")
    scene = _scene()
    caster = get_backend("embree").build(scene)
    assert resolve_caster(scene, caster) is caster
    with pytest.raises(RimrError, match="different scene"):
        resolve_caster(Scene(scene.objects[:1]), caster)


@pytest.mark.skipif(mitsuba_unavailable_reason() is not None, reason=f"Mitsuba cannot run here: "
                    f"{mitsuba_unavailable_reason()}")
def test_embree_and_mitsuba_agree():
    scene = _scene()
    o, d = _rays()
    a = get_backend("embree").build(scene)
    b = get_backend("mitsuba").build(scene)
    ha, hb = a.intersect(o, d), b.intersect(o, d)
    assert ha.hit.mean() > 0.5
    assert np.array_equal(ha.hit, hb.hit)
    same = ha.triangle == hb.triangle
    # rays through a shared edge may pick either neighbour; they still agree on the distance
    assert same.mean() > 0.999
    # Mitsuba's float32 ray-triangle test is not watertight: a ray exactly through the edge that two
    # triangles share can miss both (Embree's is). Such a ray is rare, and moved by a micrometre it
    # must agree like every other.
    gap = np.abs(np.where(ha.hit, ha.t, 0.0) - np.where(hb.hit, hb.t, 0.0))
    off = np.flatnonzero(gap >= 1e-4)
    assert len(off) <= 2, off
    for i in off:
        nudged = o[[i]] + [0.0, 0.0, 1e-6]
        assert abs(a.intersect(nudged, d[[i]]).t[0] - b.intersect(nudged, d[[i]]).t[0]) < 1e-4, i
    assert np.array_equal(ha.object_id, hb.object_id)
    tmax = np.full(len(o), 4.0)
    assert np.mean(a.occluded(o, d, tmax) == b.occluded(o, d, tmax)) > 0.999


@pytest.mark.skipif(mitsuba_unavailable_reason() is not None, reason=f"Mitsuba cannot run here: "
                    f"{mitsuba_unavailable_reason()}")
def test_tracer_gives_the_same_paths_with_both_backends():
    from rimr.simulator.geometry import look_at
    from rimr.simulator.radar.rig import load_rig
    from rimr.simulator.trace.tracer import TraceSettings, trace_paths
    scene = _scene()
    rig = load_rig("iwr6843isk")
    pose = look_at([5.0, 0.0, 1.25], [0, 0, 1.25])
    settings = TraceSettings(angular_step_deg=0.5, max_bounces=2)
    pa = trace_paths(scene, rig, pose, settings, backend="embree")
    pb = trace_paths(scene, rig, pose, settings, backend="mitsuba")
    assert abs(len(pa) - len(pb)) <= 0.002 * len(pa)
    pow_a, pow_b = (np.abs(p.amplitude) ** 2 for p in (pa, pb))
    assert abs(pow_a.sum() / pow_b.sum() - 1) < 0.01


def test_tracer_works_in_a_forked_child_after_the_parent_traced():
    import multiprocessing as mp
    from rimr.simulator.geometry import look_at
    from rimr.simulator.radar.rig import load_rig
    from rimr.simulator.trace.tracer import TraceSettings, trace_paths
    scene = _scene()
    rig = load_rig("iwr6843isk")
    pose = look_at([5.0, 0.0, 1.25], [0, 0, 1.25])
    settings = TraceSettings(angular_step_deg=0.4, max_bounces=2)
    caster = get_backend("embree").build(scene)
    parent = len(trace_paths(scene, rig, pose, settings, backend=caster))  # pools now exist here
    _FORKED.update(scene=scene, caster=caster, rig=rig, pose=pose, settings=settings)
    ctx = mp.get_context("fork")  # the child inherits the caster (not picklable) with the memory
    with ctx.Pool(1) as pool:
        child = pool.apply_async(_count_paths).get(timeout=60)
    assert child == parent


_FORKED: dict = {}


def _count_paths():
    from rimr.simulator.trace.tracer import trace_paths
    f = _FORKED
    return len(trace_paths(f["scene"], f["rig"], f["pose"], f["settings"], backend=f["caster"]))


class _NoPrimCaster(RayCaster):
    """Embree behind only the two required queries: the tracer must take its general path."""

    name = "embree-no-prim"

    def __init__(self, scene):
        self.scene, self.inner, self.calls = scene, EmbreeBackend().build(scene), 0

    def intersect(self, origins, directions, tmax=None):
        self.calls += 1
        return self.inner.intersect(origins, directions, tmax)

    def occluded(self, origins, directions, tmax):
        return self.inner.occluded(origins, directions, tmax)


def test_the_tracer_reads_declared_capabilities():
    from rimr.simulator.geometry import look_at
    from rimr.simulator.radar.rig import load_rig
    from rimr.simulator.trace.tracer import TraceSettings, trace_paths
    scene = _scene()
    assert EmbreeBackend().build(scene).capabilities.prim_queries
    plain = _NoPrimCaster(scene)
    assert not plain.capabilities.prim_queries
    with pytest.raises(NotImplementedError, match="capabilities.prim_queries"):
        plain.intersect_prim(np.zeros((1, 3), np.float32), np.ones((1, 3), np.float32), np.ones(1, np.float32))
    rig, pose = load_rig("iwr6843isk"), look_at([5.0, 0.0, 1.25], [0, 0, 1.25])
    settings = TraceSettings(angular_step_deg=0.5, max_bounces=2)
    fast = trace_paths(scene, rig, pose, settings, backend="embree")
    general = trace_paths(scene, rig, pose, settings, backend=plain)
    assert plain.calls > 0  # the general path ran (a primitive query would have raised)
    assert abs(len(fast) - len(general)) <= 0.002 * len(fast)
    power = [np.sum(np.abs(p.amplitude) ** 2) for p in (fast, general)]
    assert power[1] == pytest.approx(power[0], rel=1e-3)


def test_casters_keep_no_tracer_state_and_bad_backends_are_refused():
    import gc
    import weakref

    from rimr.simulator.geometry import look_at
    from rimr.simulator.radar.rig import load_rig
    from rimr.simulator.trace import tracer
    scene = _scene()
    caster = get_backend("embree").build(scene)
    tracer.trace_paths(scene, load_rig("iwr6843isk"), look_at([5.0, 0, 1.25], [0, 0, 1.25]),
                       tracer.TraceSettings(angular_step_deg=1.0, max_bounces=1), backend=caster)
    assert not any(k.startswith("_rimr") for k in vars(caster))
    gone = weakref.ref(caster)
    del caster
    gc.collect()
    assert gone() is None  # the tracer kept nothing that holds the caster
    with pytest.raises(RimrError, match="must be a name, a backend or a ray caster"):
        resolve_caster(scene, object())


def test_ray_threads_come_from_the_registry(monkeypatch):
    from rimr.simulator.trace.backends import default_threads
    monkeypatch.setenv("RIMR_RAY_THREADS", "3")
    assert default_threads() == 3 and EmbreeBackend().build(_scene()).threads == 3
    monkeypatch.setenv("RIMR_RAY_THREADS", "many")
    with pytest.raises(RimrError, match="RIMR_RAY_THREADS='many' must be an integer"):
        default_threads()
