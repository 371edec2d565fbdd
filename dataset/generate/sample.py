"""One dataset sample: the scene of (mesh, orientation, seed), and per view paths -> IF, depth; GT.

`make_sample_fn(config)` returns g -> per-sample arrays (shard keys without the sample axis). It is
built once per worker process (meshes load lazily and stay cached). Every random draw comes from the
sample seed (`config.sample_seed`): the scene (yaw jitter, speckle, clutter), the receiver noise of
each view and the GT surface samples each get their own child stream of
`np.random.SeedSequence(seed)`, so a sample is reproducible from (config, seed) alone. (The tracer's
tube grid is fixed; the stream once used for ray jitter is still spawned, so the others keep their
places.)
"""
from __future__ import annotations

import dataclasses
import logging
from typing import Any, Callable

import numpy as np

from rimr.simulator import camera
from rimr.simulator.radar.paths import PathSet
from rimr.simulator.radar.signal import add_thermal_noise, synthesize_if, thermal_noise_power_w
from rimr.simulator.scene import meshio
from rimr.simulator.scene.scenarios import ScenarioConfig, build_scene
from rimr.simulator.trace.backends import get_backend
from rimr.simulator.trace.tracer import TraceSettings, scattering_model, trace_paths

from .. import processing
from .config import GenerateConfig, sample_seed

log = logging.getLogger(__name__)

#: child streams of a sample's SeedSequence
_SCENE, _TRACE, _NOISE, _GT, _NOISE_SAR = range(5)


def orientation_step(orientation: int, orientations: int, yaw_step_deg: float) -> int:
    """The scenario's yaw step for orientation index o of N: N < steps spreads the N orientations
    evenly over the full turn (so a small dataset still sees every side), otherwise o mod steps."""
    steps = max(1, int(round(360.0 / yaw_step_deg)))
    if orientations < steps:
        return (orientation * steps) // orientations
    return orientation % steps


def _seed_int(seq: np.random.SeedSequence) -> int:
    return int(seq.generate_state(2, np.uint32).astype(np.uint64) @ np.array([1, 2 ** 32], np.uint64))


def _sample_scene(config: GenerateConfig, scenario: ScenarioConfig, obj_asset: meshio.MeshAsset, g: int):
    """(seed, child streams, scene) of global sample g: the scene exactly as generate builds it."""
    m, o = config.sample(g)
    seed = sample_seed(config.sample_hash, g)
    streams = np.random.SeedSequence(seed).spawn(5)
    # "random": build_scene draws the yaw step from the scene seed (a function of the sample seed)
    k = orientation_step(o, config.orientations, scenario.yaw_step_deg) if config.yaws == "spread" else None
    scene, _ = build_scene(scenario, obj_asset, _seed_int(streams[_SCENE]), config.rig, orientation=k)
    return seed, streams, scene


def trace_sample(config: GenerateConfig, g: int) -> tuple[Any, list[PathSet]]:
    """The scene of global sample g and its radar paths per view, as generate traces them (the IF
    of a view is `synthesize_if` of its paths plus the receiver noise)."""
    e = config.meshes[config.sample(g)[0]]
    obj_asset = meshio.load_mesh(e.path, name=e.name, **e.hints)
    _, _, scene = _sample_scene(config, ScenarioConfig(**config.scenario), obj_asset, g)
    caster = get_backend(config.backend).build(scene)
    settings = TraceSettings(**config.trace)
    return scene, [trace_paths(scene, config.rig, pose, settings, backend=caster) for pose in config.rig.views.poses()]


def make_sample_fn(config: GenerateConfig) -> Callable[[int], dict[str, Any]]:
    """The per-sample simulation for `config` (g -> arrays); see the module docstring."""
    rig = config.rig
    sar_rig = config.sar_rig
    scenario = ScenarioConfig(**config.scenario)
    settings = TraceSettings(**config.trace)
    poses = rig.views.poses()  # V 4 4
    assets: dict[int, meshio.MeshAsset] = {}
    backend = get_backend(config.backend)
    static = {
        "radar/antennas": rig.virtual_positions_m.astype(np.float32),
        "radar/tx": rig.tx_positions_m.astype(np.float32),
        "radar/rx": rig.rx_positions_m.astype(np.float32),
        "camera/intrinsics": rig.camera.intrinsics.astype(np.float32),
    }
    if sar_rig is not None:
        static.update({"radar_sar/antennas": sar_rig.virtual_positions_m.astype(np.float32),
                       "radar_sar/tx": sar_rig.tx_positions_m.astype(np.float32),
                       "radar_sar/rx": sar_rig.rx_positions_m.astype(np.float32)})
    scene_attr = {"scenario": config.scenario, "trace": dataclasses.asdict(settings), "quality": config.quality,
                  "scattering": scattering_model(rig, settings),
                  "noise": {"model": "thermal", "power_w": thermal_noise_power_w(rig)},
                  "gt_points": config.gt_points, "backend": config.backend}

    def asset(m: int) -> meshio.MeshAsset:
        if m not in assets:
            e = config.meshes[m]
            assets[m] = meshio.load_mesh(e.path, name=e.name, **e.hints)
        return assets[m]

    def simulate(g: int) -> dict[str, Any]:
        obj_asset = asset(config.sample(g)[0])
        seed, streams, scene = _sample_scene(config, scenario, obj_asset, g)
        s_noise, s_gt, s_noise_sar = streams[_NOISE], streams[_GT], streams[_NOISE_SAR]
        target = scene.by_id(scene.target_ids[0])
        caster = backend.build(scene)
        depth_caster = camera.depth_caster(scene, config.backend)
        noise_rng = np.random.default_rng(s_noise)
        noise_sar_rng = np.random.default_rng(s_noise_sar)
        sig, depth, cubes, peaks, sig_sar = [], [], [], [], []
        for pose in poses:
            paths = trace_paths(scene, rig, pose, settings, backend=caster)
            x = add_thermal_noise(synthesize_if(paths, rig), rig, noise_rng)  # A N complex64
            sig.append(x)
            if config.cache_cubes:
                # stored relative to the view's peak: raw magnitudes (sqrt(W)) of weak scenes lie below
                # float16's normal range, where its steps are a large share of the peak
                cube = processing.radar_cube(x, rig)
                peaks.append(np.float32(cube.max()))
                cubes.append((cube / max(float(peaks[-1]), float(np.finfo(np.float32).tiny))).astype(np.float16))
            if sar_rig is not None:
                sig_sar.append(add_thermal_noise(synthesize_if(paths, sar_rig), sar_rig, noise_sar_rng))
            depth.append(camera.render_depth(scene, rig, pose, backend=depth_caster))
        out: dict[str, Any] = dict(static)
        out.update({
            "radar/if": np.stack(sig).astype(np.complex64),
            "camera/depth": np.stack(depth).astype(np.float32),
            "pose/sensor_to_world": poses.astype(np.float32),
            "object/points": camera.object_points(target, config.gt_points, np.random.default_rng(s_gt),
                                                  depth_caster),
            "object/to_world": target.pose.astype(np.float32),
            "object/box": camera.object_box(target),
            "object/mesh": np.array(obj_asset.name, dtype=object),
            "object/category": np.array(obj_asset.category, dtype=object),
            "sample/seed": np.int64(seed),
            "scene": scene_attr,
        })
        if cubes:
            out["radar/cube"] = np.stack(cubes)
            out["radar/cube_peak"] = np.array(peaks, np.float32)
        if sig_sar:
            out["radar_sar/if"] = np.stack(sig_sar).astype(np.complex64)
        return out

    return simulate
