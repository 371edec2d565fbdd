"""Real captures <-> datasets.

A capture folder holds, per sample, one DCA1000 `.bin` + JSON sidecar per view, optional depth
images from a depth camera (16-bit PNG in millimetres, or `.npy` in metres), and the sensor poses,
all listed in `captures.toml`:

```toml
rig = "3drimr-2snap"        # preset name or a .toml path relative to this folder; used when a
                            # sidecar carries no rig (a real capture); must match the frame layout
depth_png_scale_m = 0.001   # metres per PNG count (ZED and RealSense write millimetres)

[[sample]]
name = "lbox-000"           # optional; stored as object/mesh
category = "lbox"           # optional
  [[sample.view]]
  bin = "lbox-000/view0.bin"
  depth = "lbox-000/view0_depth.png"     # optional
  sensor_to_world = [[0,0,-1,5],[1,0,0,0],[0,-1,0,1.25],[0,0,0,1]]   # or position_m + look_at_m
```

`import_captures` turns such a folder into a dataset in the shard format (radar/if from the ADC
codes, camera/depth where every view has one, pose/sensor_to_world), so real data trains and tests like
synthetic data. `export_captures` writes a dataset's samples as such a folder (what a real rig records),
which is how the importer is tested.
"""
from __future__ import annotations

import hashlib
import json
import logging
from pathlib import Path

import numpy as np

from rimr.simulator.radar.dca1000 import read_capture, write_capture
from rimr.simulator.errors import RimrError
from rimr.simulator.geometry import look_at
from rimr.simulator.provenance import generator
from rimr.simulator.radar.rig import Rig, load_rig
from rimr.simulator.files import atomic_output_folder, read_toml, sha256_file

from .shards import open_dataset, write_manifest, write_shard

log = logging.getLogger(__name__)

CAPTURES_FILE = "captures.toml"
DEFAULT_PNG_SCALE_M = 0.001


def _read_depth(path: Path, png_scale_m: float, camera_shape: tuple[int, int]) -> np.ndarray:
    if not path.is_file():
        raise RimrError(f"{path}: depth image not found")
    if path.suffix.lower() == ".npy":
        try:
            depth = np.load(path, allow_pickle=False).astype(np.float32)
        except (ValueError, OSError) as exc:
            raise RimrError(f"{path}: not a readable .npy depth image ({exc})") from None
    elif path.suffix.lower() == ".png":
        from PIL import Image, UnidentifiedImageError

        try:
            with Image.open(path) as im:
                if im.mode not in ("I;16", "I;16B", "I;16L", "I"):
                    raise RimrError(f"{path}: depth PNG must be 16-bit greyscale, got mode {im.mode}")
                depth = np.asarray(im, dtype=np.float64) * png_scale_m
        except (UnidentifiedImageError, OSError) as exc:
            raise RimrError(f"{path}: not a readable PNG ({exc})") from None
        depth = depth.astype(np.float32)
    else:
        raise RimrError(f"{path}: depth images must be .png (16-bit) or .npy")
    if depth.shape != camera_shape:
        raise RimrError(f"{path}: depth image is {depth.shape[1]} x {depth.shape[0]}, the rig's camera is "
                        f"{camera_shape[1]} x {camera_shape[0]}")
    if not np.all(np.isfinite(depth)) or depth.min() < 0:
        raise RimrError(f"{path}: depth must be finite and >= 0 (0 = no surface)")
    return depth


def _pose(view: dict, where: str) -> np.ndarray:
    if "sensor_to_world" in view:
        pose = np.asarray(view["sensor_to_world"], float)
        if pose.shape != (4, 4) or not np.allclose(pose[3], [0, 0, 0, 1]):
            raise RimrError(f"{where}: sensor_to_world must be a 4 x 4 rigid pose")
        r = pose[:3, :3]
        if not np.allclose(r.T @ r, np.eye(3), atol=1e-4) or np.linalg.det(r) < 0:
            raise RimrError(f"{where}: sensor_to_world rotation is not orthonormal and right-handed")
        return pose
    if "position_m" in view and "look_at_m" in view:
        try:
            return look_at(view["position_m"], view["look_at_m"])
        except ValueError as exc:
            raise RimrError(f"{where}: {exc}") from None
    raise RimrError(f"{where}: give sensor_to_world (4 x 4) or position_m and look_at_m")


def import_captures(folder: str | Path, out: str | Path, *, overwrite: bool = False) -> Path:
    """Convert a capture folder (see module docstring) into a one-shard dataset folder at `out`."""
    folder, out = Path(folder), Path(out)
    index_path = folder / CAPTURES_FILE
    if not index_path.is_file():
        raise RimrError(f"{index_path}: not found (a capture folder lists its files in {CAPTURES_FILE})")
    index = read_toml(index_path)
    samples = index.get("sample")
    if not isinstance(samples, list) or not samples:
        raise RimrError(f"{index_path}: no [[sample]] entries")
    writer = atomic_output_folder(out, "output folder exists and is not empty (use --overwrite)", overwrite=overwrite)
    png_scale = float(index.get("depth_png_scale_m", DEFAULT_PNG_SCALE_M))
    fallback_rig: Rig | None = None
    if "rig" in index:
        rig_ref = str(index["rig"])
        fallback_rig = load_rig(folder / rig_ref if rig_ref.endswith(".toml") else rig_ref)

    rig: Rig | None = None
    ifs, depths, poses, names, cats = [], [], [], [], []
    num_views = None
    for s, sample in enumerate(samples):
        where = f"{index_path} sample {s}"
        views = sample.get("view")
        if not isinstance(views, list) or not views:
            raise RimrError(f"{where}: no [[sample.view]] entries")
        if num_views is None:
            num_views = len(views)
        elif len(views) != num_views:
            raise RimrError(f"{where}: {len(views)} views, earlier samples have {num_views}")
        s_if, s_depth, s_pose = [], [], []
        for v, view in enumerate(views):
            vwhere = f"{where} view {v}"
            if "bin" not in view:
                raise RimrError(f"{vwhere}: 'bin' (the DCA1000 capture) is missing")
            cap = read_capture(folder / view["bin"])
            cap_rig = cap.rig or fallback_rig
            if cap_rig is None:
                raise RimrError(f"{folder / view['bin']}: sidecar has no rig and {CAPTURES_FILE} names none")
            if rig is None:
                rig = cap_rig
            elif cap_rig.to_json() != rig.to_json():
                raise RimrError(f"{folder / view['bin']}: rig differs from the first capture's")
            x = cap.to_if(rig)
            if x.shape != (rig.num_antennas, rig.chirp.num_samples):
                x = x.reshape(-1, rig.num_antennas, rig.chirp.num_samples)
                if len(x) != 1:
                    raise RimrError(f"{folder / view['bin']}: holds {len(x)} measurements; a view "
                                    "capture must hold one (one frame per slider stop)")
                x = x[0]
            s_if.append(x)
            s_pose.append(_pose(view, vwhere))
            if "depth" in view:
                s_depth.append(_read_depth(folder / view["depth"], png_scale,
                                           (rig.camera.height, rig.camera.width)))
        if len(views) != rig.views.count:
            raise RimrError(f"{where}: {len(views)} views, rig {rig.name!r} has {rig.views.count}; a sample "
                            "holds one capture per view of the rig")
        ifs.append(np.stack(s_if))
        poses.append(np.stack(s_pose))
        depths.append(np.stack(s_depth) if len(s_depth) == num_views else None)
        names.append(str(sample.get("name", f"capture-{s:05d}")))
        cats.append(str(sample.get("category", "unknown")))

    assert rig is not None  # at least one view was read above
    arrays: dict[str, np.ndarray] = {
        "radar/if": np.stack(ifs).astype(np.complex64),
        "radar/antennas": rig.virtual_positions_m.astype(np.float32),
        "radar/tx": rig.tx_positions_m.astype(np.float32),
        "radar/rx": rig.rx_positions_m.astype(np.float32),
        "pose/sensor_to_world": np.stack(poses).astype(np.float32),
        "object/mesh": np.array(names, dtype=object),
        "object/category": np.array(cats, dtype=object),
        "sample/seed": np.arange(len(samples), dtype=np.int64),
    }
    if all(d is not None for d in depths):
        arrays["camera/depth"] = np.stack(depths).astype(np.float32)
        arrays["camera/intrinsics"] = rig.camera.intrinsics.astype(np.float32)
    elif any(d is not None for d in depths):
        log.warning("some samples have depth images and some do not: depth is left out")

    source = {"kind": "captures", "folder": str(folder.resolve()),
              "captures_toml_sha256": sha256_file(index_path)}
    config_hash = hashlib.sha256(json.dumps(source, sort_keys=True).encode()).hexdigest()[:16]
    attrs = {"rig": rig.to_json(), "scene": json.dumps({"scenario": "real-captures"}),
             "generator": json.dumps(generator(config_hash, tool="rimr-sim import-captures", **source),
                                     sort_keys=True)}
    with writer as tmp:
        digest = write_shard(tmp / "shard-00000.h5", arrays, attrs)
        write_manifest(tmp, [{"file": "shard-00000.h5", "num_samples": len(samples), "sha256": digest}],
                       config_hash=config_hash, split=[str(s.get("split", "test")) for s in samples],
                       extra={"source": source})
    return out


def export_captures(dataset: str | Path, out: str | Path, samples: list[int] | None = None,
                    *, depth_format: str = "png") -> Path:
    """Write samples of a dataset as a capture folder: what a real four-view rig would record."""
    ds = open_dataset(dataset)
    out = Path(out)
    folder = atomic_output_folder(out, "output folder exists and is not empty")
    if depth_format not in ("png", "npy"):
        raise RimrError(f"depth format must be png or npy, got {depth_format!r}")
    samples = list(range(len(ds))) if samples is None else samples
    for i in samples:
        if not 0 <= i < len(ds):
            raise RimrError(f"{dataset}: --sample {i} out of range 0..{len(ds) - 1}")
    with folder as tmp:
        _export(ds, tmp, samples, depth_format, Path(dataset))
    return out


def _export(ds, out: Path, samples: list[int], depth_format: str, dataset: Path) -> None:
    """Write the capture folder's files into `out` (a fresh temporary folder)."""
    rig = ds.rig
    has_depth = ds.has("camera/depth")
    lines = [f"# exported by rimr-sim export-captures from {Path(dataset).resolve()}",
             f"depth_png_scale_m = {DEFAULT_PNG_SCALE_M}", ""]
    split = ds.split
    for i in samples:
        keys = ["radar/if", "pose/sensor_to_world"] + (["camera/depth"] if has_depth else [])
        keys += [k for k in ("object/mesh", "object/category") if ds.has(k)]
        rec = ds.read(i, keys)
        name = str(rec.get("object/mesh", "sample"))
        stem = f"sample-{i:05d}"
        (out / stem).mkdir()
        lines += ["[[sample]]", f'name = "{name}"', f'category = "{rec.get("object/category", "unknown")}"',
                  f'split = "{split[i] if split is not None else "test"}"']
        for v in range(rec["radar/if"].shape[0]):
            write_capture(out / stem / f"view{v}.bin", rec["radar/if"][v], rig)
            lines += ["  [[sample.view]]", f'  bin = "{stem}/view{v}.bin"']
            if has_depth:
                depth = rec["camera/depth"][v]
                if depth_format == "png":
                    from PIL import Image

                    counts = np.clip(np.round(depth / DEFAULT_PNG_SCALE_M), 0, 65535).astype(np.uint16)
                    Image.fromarray(counts).save(out / stem / f"view{v}_depth.png")
                    lines.append(f'  depth = "{stem}/view{v}_depth.png"')
                else:
                    np.save(out / stem / f"view{v}_depth.npy", depth.astype(np.float32))
                    lines.append(f'  depth = "{stem}/view{v}_depth.npy"')
            pose = np.asarray(rec["pose/sensor_to_world"][v], float)
            lines.append("  sensor_to_world = " + json.dumps(np.round(pose, 7).tolist()))
        lines.append("")
    (out / CAPTURES_FILE).write_text("\n".join(lines))
