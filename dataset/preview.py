"""Look at a dataset: a text summary with validation (`describe`) and a one-page picture (`preview`)."""
from __future__ import annotations

import json
from collections import Counter
from pathlib import Path

import h5py
import numpy as np
from matplotlib import colormaps
from matplotlib.figure import Figure

from rimr.simulator.errors import RimrError
from rimr.simulator.files import atomic_file

from . import processing
from .backproject import depth_to_points
from .shards import open_dataset, read_manifest


def _size(n: float) -> str:
    for unit in ("B", "KB", "MB", "GB"):
        if n < 1024 or unit == "GB":
            return f"{n:.1f} {unit}" if unit != "B" else f"{int(n)} B"
        n /= 1024.0
    return f"{n:.1f} GB"


def describe(root: str | Path, verify: str = "checksum") -> tuple[str, str | None]:
    """(a multi-line summary of a dataset folder, the problem that makes it unusable or None).

    A missing or corrupt shard, a checksum or schema mismatch, a shard whose arrays contradict the
    contract, its rig or its siblings, and (verify="checksum") a non-finite value are a RimrError;
    an incomplete dataset is summarised, with the problem saying what is missing."""
    root = Path(root)
    manifest = read_manifest(root)
    ds = open_dataset(root, verify="full" if verify == "checksum" else verify, allow_partial=True)
    lines = []
    split = Counter(ds.split)
    n_bytes = sum(p.stat().st_size for p in ds.shard_files)
    with h5py.File(ds.shard_files[0], "r") as f:
        keys: list[tuple[str, str, tuple]] = []
        f.visititems(lambda name, obj: keys.append(
            (name, "utf-8 str" if h5py.check_string_dtype(obj.dtype) else str(obj.dtype), obj.shape))
            if isinstance(obj, h5py.Dataset) else None)
        n_views = f["pose/sensor_to_world"].shape[1] if "pose/sensor_to_world" in f else \
            f["radar/if"].shape[1] if "radar/if" in f else 1
    split_text = ", ".join(f"{k} {v}" for k, v in sorted(split.items()))
    lines.append(f"dataset {root}: {len(ds)} samples ({split_text}) in {len(ds.shard_files)} shards, "
                 f"{n_views} views each, {_size(n_bytes)} ({_size(n_bytes / max(1, len(ds) * n_views))} per view)")
    gen = ds.attr_json("generator") or {}
    lines.append(f"config {manifest['config_hash'][:16]}  generator {gen.get('package', '?')} "
                 f"{gen.get('version', '?')} (revision {str(gen.get('revision', '?'))[:12]})")
    rig = ds.rig
    c = rig.chirp
    lines.append(f"rig {rig.name}: {rig.num_antennas} virtual antennas, {c.num_samples} samples at "
                 f"{c.sample_rate_hz / 1e6:.3f} Msps, f0 {c.start_freq_hz / 1e9:.2f} GHz, range bin "
                 f"{c.range_resolution_m * 100:.2f} cm, max range {c.max_range_m:.2f} m, camera "
                 f"{rig.camera.width}x{rig.camera.height}, views {rig.views.layout} x {rig.views.count}, angle window "
                 f"{rig.cube.angle_window}")
    scene = ds.attr_json("scene")
    if scene:
        lines.append("scene " + _scene_summary(scene))
    config = manifest.get("config") or {}
    if config.get("meshes"):
        meshes = ", ".join(f"{m['name']} ({m['category']})" for m in config["meshes"])
        lines.append(f"meshes ({len(config['meshes'])}): {meshes}; {config.get('orientations')} orientations "
                     f"each ({config.get('yaws', 'spread')} yaws), quality {config.get('quality')}, seed {config.get('seed')}")
    lines.append("arrays (first shard):")
    for name, dtype, shape in sorted(keys):
        lines.append(f"  {name:24s} {dtype:10s} {list(shape)}")
    expected = manifest.get("expected_shards")
    done = {e.get("index") for e in manifest["shards"]}
    missing = sorted(set(expected or []) - done)
    check = ("sha256 of every shard, every value finite" if verify == "checksum"
             else "shards open, schema and layout only")
    lines.append(f"checks: manifest ok, schema {manifest['schema_version']}, arrays fit the contract and the rig, "
                 f"{check} ok")
    ds.close()
    if missing:
        return "\n".join(lines), (f"{root}: dataset incomplete, {len(missing)} of {len(expected)} planned shards "
                                  "not finished (rerun the generate command to resume)")
    return "\n".join(lines), None


def _scene_summary(scene: dict) -> str:
    """One line: scenario name, ground, clutter, ray step, bounces, noise."""
    sc = scene.get("scenario", {})
    tr = scene.get("trace", {})
    parts = [f"scenario {sc.get('name', '?')}"]
    if sc:
        parts.append(f"ground {sc.get('ground_material') if sc.get('ground') else 'none'}")
        if sc.get("room_size_m"):
            parts.append(f"walls {sc.get('wall_material')} {sc.get('room_size_m')}")
        if sc.get("distractor"):
            parts.append("flag-robot distractor")
        parts.append(f"yaw step {sc.get('yaw_step_deg')} +- {sc.get('yaw_jitter_deg')} deg")
    if tr:
        parts.append(f"quality {scene.get('quality', '?')}: tube step {tr.get('angular_step_deg')} deg, "
                     f"{tr.get('max_bounces')} bounces, edges {'on' if tr.get('edges') else 'off'}")
    model = scene.get("scattering")
    if model:
        parts.append(f"scattering {model.get('model')} v{model.get('version')} at "
                     f"{float(model.get('frequency_hz', 0)) / 1e9:.2f} GHz, polarisation "
                     f"{model.get('polarization_deg')} deg (docs/physics.md)")
    noise = scene.get("noise")
    if noise:
        parts.append(f"noise {noise.get('model')} {noise.get('power_w', 0):.3g} W/sample")
    if not sc and not tr:
        return json.dumps(scene, sort_keys=True)[:300]
    return ", ".join(parts)


def _db(x: np.ndarray, floor_db: float = -40.0) -> np.ndarray:
    x = np.asarray(x, np.float64)
    return np.maximum(20.0 * np.log10(np.maximum(x, 1e-30) / max(x.max(), 1e-30)), floor_db)


def _box_corners_xy(box: np.ndarray) -> np.ndarray:
    cx, cy, _, length, width, _, yaw = (float(v) for v in box)
    c, s = np.cos(yaw), np.sin(yaw)
    local = np.array([[1, 1], [1, -1], [-1, -1], [-1, 1], [1, 1]]) * [length / 2, width / 2]
    return local @ np.array([[c, s], [-s, c]]) + [cx, cy]


def _save(fig: Figure, out: str | Path, dpi: int) -> Path:
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    with atomic_file(out) as tmp:
        fig.savefig(tmp, dpi=dpi, format="png")
    return out


def preview(root: str | Path, index: int, out: str | Path) -> Path:
    """Write one PNG for sample `index`: rig layout from above, per view the radar cube (front and
    top max projections, dB) and the depth image, the GT cloud and the back-projected depth union."""
    ds = open_dataset(root, verify="quick", allow_partial=True)
    if not 0 <= index < len(ds):
        raise RimrError(f"{root}: --sample {index} out of range 0..{len(ds) - 1}")
    keys = [k for k in ("radar/if", "radar/cube", "camera/depth", "pose/sensor_to_world", "object/points",
                        "object/box", "object/mesh", "object/category", "sample/seed") if ds.has(k)]
    d = ds.read(index, keys)
    rig = ds.rig
    poses = np.asarray(d["pose/sensor_to_world"], np.float64)
    n_views = len(poses)
    has_radar = "radar/if" in d or "radar/cube" in d
    has_depth = "camera/depth" in d
    k_mat = ds.static("camera/intrinsics") if ds.has("camera/intrinsics") else rig.camera.intrinsics

    ncols = 3
    fig = Figure(figsize=(17, 4.2 * (n_views + 1)), layout="constrained")
    grid = fig.add_gridspec(n_views + 1, ncols)
    title = f"{Path(root).name}  sample {index}"
    if "object/mesh" in d:
        title += f": {d['object/mesh']} ({d.get('object/category', '?')}), seed {d.get('sample/seed')}"
    fig.suptitle(title, fontsize=14)

    # rig layout from above
    ax = fig.add_subplot(grid[0, 0])
    gt = np.asarray(d.get("object/points", np.zeros((0, 3))), np.float64)
    if len(gt):
        ax.scatter(gt[:, 0], gt[:, 1], s=0.5, c="0.6", label="GT points")
    if "object/box" in d:
        corners = _box_corners_xy(d["object/box"])
        ax.plot(corners[:, 0], corners[:, 1], "k-", lw=1.5, label="object box")
    colors = colormaps["tab10"](np.arange(n_views) % 10)
    for v, pose in enumerate(poses):
        eye, fwd = pose[:3, 3], pose[:3, 2]
        ax.plot(eye[0], eye[1], "^", color=colors[v], ms=10)
        ax.annotate("", xy=eye[:2] + 1.5 * fwd[:2], xytext=eye[:2],
                    arrowprops={"arrowstyle": "->", "color": colors[v], "lw": 2})
        ax.text(eye[0], eye[1] + 0.4, f"view {v}", color=colors[v], ha="center")
    ax.set_aspect("equal")
    ax.set_xlabel("world x [m]")
    ax.set_ylabel("world y [m]")
    ax.set_title("rig layout (top view)")
    ax.legend(loc="lower right", fontsize=8)

    # clouds: GT and back-projected union, side by side from the same oblique viewpoint
    union = np.zeros((0, 3))
    if has_depth:
        union = np.concatenate([depth_to_points(dep, k_mat, pose) for dep, pose in zip(d["camera/depth"], poses)])
    lim_src = gt if len(gt) else union
    centre = lim_src.mean(axis=0) if len(lim_src) else np.zeros(3)
    half = max(float(np.abs(lim_src - centre).max()) if len(lim_src) else 1.0, 0.5)
    for col, (pts, name) in enumerate(((gt, f"GT cloud ({len(gt)} points)"),
                                       (union, f"back-projected depth, {n_views} views ({len(union)} points)")),
                                      start=1):
        ax = fig.add_subplot(grid[0, col], projection="3d")
        if len(pts):
            step = max(1, len(pts) // 20000)
            p = pts[::step]
            ax.scatter(p[:, 0], p[:, 1], p[:, 2], s=0.4, c=p[:, 2], cmap="viridis")
        ax.set_xlim(centre[0] - half, centre[0] + half)
        ax.set_ylim(centre[1] - half, centre[1] + half)
        ax.set_zlim(max(0.0, centre[2] - half), centre[2] + half)
        ax.set_box_aspect((1, 1, 0.6))
        ax.view_init(elev=25, azim=-60)
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
        ax.set_zlabel("z [m]")
        ax.set_title(name)

    # per view: cube front / top projections and the depth image
    if has_radar:
        u = processing.azimuth_sines(rig)
        w = processing.elevation_sines(rig)
        rng_m = processing.range_axis_m(rig)
        az_deg = np.degrees(np.arcsin(np.clip(u, -1, 1)))
        el_deg = np.degrees(np.arcsin(np.clip(w, -1, 1)))
    for v in range(n_views):
        if has_radar:
            if "radar/cube" in d:
                cube = np.asarray(d["radar/cube"][v], np.float32)
            else:
                cube = processing.radar_cube(d["radar/if"][v], rig)
            front = _db(cube.max(axis=2))  # Az El
            top = _db(cube.max(axis=1))  # Az R
            ax = fig.add_subplot(grid[v + 1, 0])
            im = ax.pcolormesh(az_deg, el_deg, front.T, shading="nearest", cmap="magma", vmin=-40, vmax=0)
            ax.set_xlabel("azimuth [deg]")
            ax.set_ylabel("elevation [deg]")
            ax.set_title(f"view {v}: radar cube, front (max over range)")
            fig.colorbar(im, ax=ax, label="dB re peak", shrink=0.9, pad=0.01)
            ax = fig.add_subplot(grid[v + 1, 1])
            im = ax.pcolormesh(az_deg, rng_m, top.T, shading="nearest", cmap="magma", vmin=-40, vmax=0)
            centre_w = np.asarray(d["object/box"][:3], np.float64) if "object/box" in d else \
                np.array([*rig.views.center_m, 0.0])
            dist = float(np.linalg.norm(poses[v][:3, 3] - centre_w))
            half_m = rig.views.scene_radius_m
            ax.set_ylim(max(0.0, dist - half_m), min(float(rng_m[-1]), dist + half_m))
            ax.set_xlabel("azimuth [deg]")
            ax.set_ylabel("range [m]")
            ax.set_title(f"view {v}: radar cube, top (max over elevation)")
            fig.colorbar(im, ax=ax, label="dB re peak", shrink=0.9, pad=0.01)
        if has_depth:
            ax = fig.add_subplot(grid[v + 1, 2])
            dep = np.asarray(d["camera/depth"][v], np.float32)
            shown = np.where(dep > 0, dep, np.nan)
            valid = dep[dep > 0]
            im = ax.imshow(shown, cmap="turbo", vmin=valid.min() if len(valid) else 0,
                           vmax=valid.max() if len(valid) else 1)
            ax.set_title(f"view {v}: depth ({len(valid)} pixels with surface)")
            ax.set_xlabel("u [px]")
            ax.set_ylabel("v [px]")
            fig.colorbar(im, ax=ax, label="depth [m]", shrink=0.9, pad=0.01)
    return _save(fig, out, dpi=80)


def preview_parts(root: str | Path, index: int, out: str | Path, meshes: list[str | Path]) -> Path:
    """Write one PNG for sample `index` that splits each view's radar cube into single-bounce,
    multipath and diffraction parts (`parts.PARTS`). The sample is traced again from the dataset's
    configuration (its meshes found by content among `meshes`), noise-free; the panels share one dB
    scale per view, relative to the total's peak."""
    from .generate.config import config_from_manifest
    from .generate.sample import trace_sample
    from .parts import PARTS, diffuse_mask, part_cubes

    root = Path(root)
    manifest = read_manifest(root)
    cfg = config_from_manifest(root, manifest, meshes)
    if not 0 <= index < cfg.num_samples:
        raise RimrError(f"{root}: --sample {index} out of range 0..{cfg.num_samples - 1}")
    rig = cfg.rig
    _, views = trace_sample(cfg, index)
    u, w = processing.azimuth_sines(rig), processing.elevation_sines(rig)
    az_deg = np.degrees(np.arcsin(np.clip(u, -1, 1)))
    el_deg = np.degrees(np.arcsin(np.clip(w, -1, 1)))
    rng_m = processing.range_axis_m(rig)
    cols = ("total", *PARTS)
    fig = Figure(figsize=(4.4 * len(cols), 3.6 * 2 * len(views) + 0.6), layout="constrained")
    grid = fig.add_gridspec(2 * len(views), len(cols))
    m, o = cfg.sample(index)
    fig.suptitle(f"{root.name} sample {index}: {cfg.meshes[m].name}, orientation {o}, quality {cfg.quality}"
                 " - cube split by scattering (noise-free, dB re the total's peak per view)", fontsize=13)
    for v, paths in enumerate(views):
        cubes = part_cubes(paths, rig)
        peak = max(float(cubes["total"].max()), 1e-30)
        energy = float(np.sum(cubes["total"] ** 2)) or 1.0
        dif = float(np.sum(np.abs(paths.amplitude[diffuse_mask(paths)]) ** 2) /
                    max(np.sum(np.abs(paths.amplitude) ** 2), 1e-300))
        for c, name in enumerate(cols):
            cube = cubes[name]
            share = float(np.sum(cube ** 2)) / energy
            label = f"{name}: {share:.0%} of the energy" + (f", {dif:.0%} diffuse paths" if name == "total" else "")
            for r, (img, x_ax, y_ax, ylab) in enumerate((
                    (cube.max(axis=2), az_deg, el_deg, "elevation [deg]"),
                    (cube.max(axis=1), az_deg, rng_m, "range [m]"))):
                ax = fig.add_subplot(grid[2 * v + r, c])
                db = np.maximum(20.0 * np.log10(np.maximum(img, 1e-30) / peak), -40.0)
                im = ax.pcolormesh(x_ax, y_ax, db.T, shading="nearest", cmap="magma", vmin=-40, vmax=0)
                if r == 1:
                    lit = np.flatnonzero(cubes["total"].max(axis=(0, 1)) > peak * 1e-2)
                    if len(lit):
                        ax.set_ylim(rng_m[max(lit[0] - 8, 0)], rng_m[min(lit[-1] + 8, len(rng_m) - 1)])
                ax.set_xlabel("azimuth [deg]")
                ax.set_ylabel(ylab)
                ax.set_title(f"view {v}, {label}" if r == 0 else f"view {v}, {name}: top (max over elevation)",
                             fontsize=9)
            if c == len(cols) - 1:
                fig.colorbar(im, ax=ax, label="dB", shrink=0.9, pad=0.01)
    return _save(fig, out, dpi=70)
