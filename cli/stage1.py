"""rimr train / predict / evaluate stage1: radar cube -> depth image."""
from __future__ import annotations

import functools
import json
import math
import time
from pathlib import Path

import click

from rimr.simulator.errors import RimrError
from rimr.simulator.files import write_json, write_text

from .training import choose_device, progress, resume_and_fit, training_options

#: the paper's Table I (medians on its own data; HawkEye's row is the mean of its three settings)
PAPER_TABLE_I = {
    "3DRIMR cars (paper)": [0.16, 0.84, 0.37, 0.10, 4.8, 1.9, 15.4],
    "3DRIMR L-box scaled (paper)": [0.08, 0.32, 0.34, 0.03, 12.4, 0.2, 16.1],
    "HawkEye avg (paper)": [0.34, 0.65, 0.37, 0.09, 28.7, 1.8, 12.8],
}
COLUMNS = [("ranging_error_m", "ranging", "m"), ("length_error_m", "length", "m"), ("width_error_m", "width", "m"),
           ("height_error_m", "height", "m"), ("orientation_error_deg", "orientation", "deg"),
           ("fictitious_pct", "% fictitious", "%"), ("missed_pct", "% missed", "%")]


def _dataset(data: Path, split: str | None, return_if: bool = False):
    from rimr.dataset.stage1 import Stage1Dataset
    ds = Stage1Dataset(data, split=None if split in (None, "all") else split, return_if=return_if)
    if len(ds) == 0:
        raise RimrError(f"{data}: no Stage-1 items in split {split!r}")
    return ds


def data_info_of(ds, data: Path, split: str | None) -> dict:
    """What the Stage-1 task needs to size its networks, from the data's rig."""
    rig = ds.rig
    return {"cube_shape": [rig.cube.azimuth_bins, rig.cube.elevation_bins, rig.cube.range_bins],
            "image_size": [rig.camera.height, rig.camera.width], "data": str(data), "split": split,
            "items": len(ds)}


def _load_generator(checkpoint: Path, device, min_depth_m: float | None = None,
                    flying_pixel_jump_m: float | None = None):
    from rimr.models.stage1 import load_generator
    from rimr.models.trainer import load_checkpoint
    ckpt = load_checkpoint(checkpoint)
    if ckpt.get("stage") != "stage1":
        raise RimrError(f"{checkpoint}: is a {ckpt.get('stage')!r} checkpoint, not stage1")
    try:
        task_overrides = {k: v for k, v in (("foreground_min_m", min_depth_m),
                                             ("flying_pixel_jump_m", flying_pixel_jump_m)) if v is not None}
        if task_overrides:
            ckpt = dict(ckpt, config=dict(ckpt["config"], task=dict(ckpt["config"]["task"], **task_overrides)))
        task, G = load_generator(ckpt)
    except (RuntimeError, KeyError, ValueError) as exc:
        raise RimrError(f"{checkpoint}: cannot rebuild G_r2i ({str(exc).splitlines()[0]})") from None
    return task, G.to(device), ckpt


def _check_rig(ds, ckpt: dict, checkpoint: Path, data: Path) -> None:
    info = ckpt.get("data_info", {})
    rig = ds.rig
    here = [rig.cube.azimuth_bins, rig.cube.elevation_bins, rig.cube.range_bins]
    if list(info.get("cube_shape", here)) != here:
        raise RimrError(f"{data}: cubes are {here}, but {checkpoint} was trained on {info.get('cube_shape')}")


@click.command("stage1")
@click.option("--data", required=True, type=click.Path(path_type=Path), help="Generated dataset folder.")
@training_options
def train_command(data, out, config_name, overrides, resume, max_steps, split) -> None:
    """Train G_r2i and D_r2i on (radar cube, depth image) pairs."""
    from rimr.models.config import Config, load_config, parse_override
    from rimr.models.stage1 import build_task
    from rimr.models.trainer import Trainer, load_checkpoint

    ckpt_path = out / "checkpoint.pt"
    if resume and ckpt_path.is_file():
        config = Config.from_dict(load_checkpoint(ckpt_path)["config"], str(ckpt_path))
        if overrides:
            config = config.replace(dict(parse_override(o) for o in overrides))
    else:
        if not resume and ckpt_path.is_file():
            raise RimrError(f"{ckpt_path}: the run folder already has a checkpoint; use --resume or another --out")
        config = load_config(config_name, list(overrides), stage="stage1")
    ds = _dataset(data, split, return_if=config.task.cube_maker == "device")
    trainer = Trainer(config, ds, out, functools.partial(build_task, rig=ds.rig),
                      data_info=data_info_of(ds, data, split), rig_json=ds.data.attrs.get("rig"), on_log=progress)
    resume_and_fit(trainer, resume, ckpt_path, f"stage1 ({config.source}) on {len(ds)} views", max_steps)


def _loader(ds, batch_size: int, workers: int):
    from torch.utils.data import DataLoader
    return DataLoader(ds, batch_size=batch_size, shuffle=False, num_workers=workers)


def _predict_batch(task, G, batch, device, size):
    from rimr.models.stage1 import resize_depth
    depth = task.predict(G, batch["cube"].to(device))
    return resize_depth(depth, size).cpu().numpy()  # B H W at the camera's size


@click.command("stage1")
@click.option("--checkpoint", required=True, type=click.Path(path_type=Path), help="Stage-1 checkpoint.pt.")
@click.option("--data", required=True, type=click.Path(path_type=Path), help="Generated dataset folder.")
@click.option("--out", required=True, type=click.Path(path_type=Path), help="Prediction dataset folder to write.")
@click.option("--batch-size", type=int, default=8, show_default=True)
@click.option("--workers", type=int, default=1, show_default=True, help="DataLoader worker processes.")
@click.option("--min-depth-m", type=float, default=None,
              help="Predicted depth below this is no surface [default: task.foreground_min_m of the checkpoint].")
@click.option("--flying-pixel-jump-m", type=float, default=None,
              help="Drop predicted silhouette pixels this far in front of a neighbour (0 = off) "
                   "[default: task.flying_pixel_jump_m of the checkpoint].")
@click.option("--device", type=click.Choice(["auto", "cpu", "cuda"]), default="auto", show_default=True)
def predict_command(checkpoint, data, out, batch_size, workers, min_depth_m, flying_pixel_jump_m, device) -> None:
    """Write predicted depth for every sample and view as a dataset in the shard format.

    The folder mirrors DIR's shards and split, with `camera/depth` replaced by predictions at the
    camera's resolution, the pose, intrinsics, object and sample groups copied, and no radar group.
    """
    import h5py
    import numpy as np
    from torch.utils.data import Subset

    from rimr.dataset.shards import read_manifest, write_manifest, write_shard

    if (out / "manifest.json").exists():
        raise RimrError(f"{out}: already holds a dataset (manifest.json); choose another --out")
    dev = choose_device(device)
    task, G, ckpt = _load_generator(checkpoint, dev, min_depth_m, flying_pixel_jump_m)
    ds = _dataset(data, None)
    _check_rig(ds, ckpt, checkpoint, data)
    manifest = read_manifest(data)
    size = (ds.rig.camera.height, ds.rig.camera.width)
    n_views = max(v for _, v in ds.items) + 1
    out.mkdir(parents=True, exist_ok=True)
    by_shard: dict[int, list[int]] = {}
    for k, (i, _) in enumerate(ds.items):
        by_shard.setdefault(ds.data.locate(i)[0], []).append(k)
    entries, done = [], 0
    for s, path in enumerate(ds.data.shard_files):
        items = by_shard.get(s, [])
        with h5py.File(path, "r") as f:
            count = int(f["pose/sensor_to_world"].shape[0])
        depth = np.zeros((count, n_views) + size, np.float32)
        for batch in _loader(Subset(ds, items), batch_size, workers):
            pred = _predict_batch(task, G, batch, dev, size)
            for b in range(pred.shape[0]):
                depth[ds.data.locate(int(batch["index"][b]))[1], int(batch["view"][b])] = pred[b]
        arrays, attrs = {"camera/depth": depth}, {}
        with h5py.File(path, "r") as f:
            def copy(name, obj):
                if isinstance(obj, h5py.Dataset) and not name.startswith("radar") and name != "camera/depth":
                    value = obj[()]
                    if h5py.check_string_dtype(obj.dtype) is not None:
                        value = np.array([v.decode() if isinstance(v, bytes) else v for v in value.reshape(-1)],
                                         dtype=object).reshape(obj.shape)
                    arrays[name] = value
            f.visititems(copy)
            attrs = {k: (v.decode() if isinstance(v, bytes) else v) for k, v in f.attrs.items()
                     if k != "schema_version"}
        attrs["stage1_prediction"] = json.dumps({"checkpoint": str(checkpoint), "step": int(ckpt["step"]),
                                                 "config": ckpt["config"]}, sort_keys=True)
        entry = next(e for e in manifest["shards"] if e["file"] == path.name)
        digest = write_shard(out / path.name, arrays, attrs)
        entries.append({"file": path.name, "num_samples": count, "sha256": digest,
                        "index": int(entry.get("index", s)), "first_index": int(entry["first_index"])})
        done += len(items)
        click.echo(f"rimr: {path.name}: {len(items)} views predicted ({done}/{len(ds)})", err=True)
    extra = {k: manifest[k] for k in ("rig", "scene", "total_samples") if k in manifest}
    if "expected_shards" in manifest:
        extra["expected_shards"] = [e["index"] for e in entries]
    extra["stage1_prediction"] = {"checkpoint": str(checkpoint), "step": int(ckpt["step"]), "source": str(data)}
    write_manifest(out, entries, config_hash=f"{manifest.get('config_hash', '')}+stage1-step{ckpt['step']}",
                   split=manifest.get("split"), extra=extra)
    click.echo(f"rimr: wrote {len(entries)} shards with {done} predicted depth images to {out}")


def _no_nan(value):
    """NaN (an undefined metric) -> null, so metrics.json is strict JSON."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: _no_nan(v) for k, v in value.items()}
    if isinstance(value, list):
        return [_no_nan(v) for v in value]
    return value


def _fmt(v: float, unit: str) -> str:
    if not math.isfinite(v):
        return "n/a"
    if unit == "m":
        return f"{100 * v:.1f} cm"
    if unit == "deg":
        return f"{v:.1f} deg"
    return f"{v:.1f}"


def markdown_table(results: dict, count: int, split: str) -> str:
    head = "| method | " + " | ".join(c[1] for c in COLUMNS) + " |"
    lines = [head, "|" + "---|" * (len(COLUMNS) + 1)]
    for name, summary in results.items():
        cells = [f"{_fmt(summary[k]['median'], u)} ({_fmt(summary[k]['mean'], u)})" for k, _, u in COLUMNS]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    for name, row in PAPER_TABLE_I.items():
        lines.append(f"| {name} | " + " | ".join(_fmt(v, u) for v, (_, _, u) in zip(row, COLUMNS)) + " |")
    return "\n".join(lines)


def convention_text(tolerance: float, fg_min: float) -> str:
    return (f"Median (mean) over views of the {{split}} split. Foreground = depth > 0; predictions below "
            f"{fg_min:g} m count as no surface. Ranging: |closest predicted - closest true range| from the "
            "sensor. Length/width/height/orientation: minimum-area ground-plane rectangle and z extent of the "
            "back-projected world points, prediction vs truth of the same view; yaw modulo 180 deg. "
            f"% fictitious / % missed: predicted / true foreground pixels with no match (a match = both have a "
            f"surface and depths within {tolerance:g} m). Paper rows: its own data (medians), for reference only.")


@click.command("stage1")
@click.option("--checkpoint", required=True, type=click.Path(path_type=Path), help="Stage-1 checkpoint.pt.")
@click.option("--data", required=True, type=click.Path(path_type=Path), help="Generated dataset folder.")
@click.option("--split", default="test", show_default=True, help="Split to score (train, test, all).")
@click.option("--out", type=click.Path(path_type=Path), default=None, help="Folder for metrics.json and metrics.md.")
@click.option("--classical", "classical_method", type=click.Choice(["cfar", "threshold"]), default="cfar",
              show_default=True, help="How the classical baseline detects peaks.")
@click.option("--tolerance", type=float, default=0.2, show_default=True,
              help="Depth agreement [m] for a pixel to count as matched.")
@click.option("--max-items", type=int, default=None, help="Score only the first N views.")
@click.option("--min-depth-m", type=float, default=None,
              help="Predicted depth below this is no surface [default: task.foreground_min_m of the checkpoint].")
@click.option("--flying-pixel-jump-m", type=float, default=None,
              help="Drop predicted silhouette pixels this far in front of a neighbour (0 = off) "
                   "[default: task.flying_pixel_jump_m of the checkpoint].")
@click.option("--batch-size", type=int, default=8, show_default=True)
@click.option("--workers", type=int, default=1, show_default=True)
@click.option("--device", type=click.Choice(["auto", "cpu", "cuda"]), default="auto", show_default=True)
def evaluate_command(checkpoint, data, split, out, classical_method, tolerance, max_items, min_depth_m,
                     flying_pixel_jump_m, batch_size,
                     workers, device) -> None:
    """HawkEye's metrics for the model and the classical CFAR baseline, beside the paper's rows."""
    from torch.utils.data import Subset

    from rimr.models.classical import classical_depth
    from rimr.models.depth_metrics import summarise, view_metrics

    if not (tolerance > 0):
        raise click.BadParameter(f"--tolerance must be > 0, got {tolerance}")
    dev = choose_device(device)
    task, G, ckpt = _load_generator(checkpoint, dev, min_depth_m, flying_pixel_jump_m)
    ds = _dataset(data, split)
    _check_rig(ds, ckpt, checkpoint, data)
    rig, size = ds.rig, (ds.rig.camera.height, ds.rig.camera.width)
    subset = Subset(ds, range(min(len(ds), max_items))) if max_items else ds
    rows = {"model": [], "classical": []}
    t0, seen = time.perf_counter(), 0
    for batch in _loader(subset, batch_size, workers):
        pred = _predict_batch(task, G, batch, dev, size)
        for b in range(pred.shape[0]):
            gt, k, pose = (batch[key][b].numpy() for key in ("depth", "intrinsics", "sensor_to_world"))
            classical = classical_depth(batch["cube"][b].numpy(), rig, k, *size, method=classical_method)
            for name, depth in (("model", pred[b]), ("classical", classical)):
                m = view_metrics(depth, gt, k, pose, tolerance)
                if m is not None:
                    rows[name].append(m)
        seen += pred.shape[0]
        click.echo(f"rimr: scored {seen}/{len(subset)} views ({time.perf_counter() - t0:.0f} s)", err=True)
    if not rows["model"]:
        raise RimrError(f"{data}: no view of split {split!r} has ground-truth foreground")
    results = {"model": summarise(rows["model"]), "classical": summarise(rows["classical"])}
    names = {f"rimr model (step {ckpt['step']})": results["model"], f"classical ({classical_method})": results["classical"]}
    table = markdown_table(names, len(rows["model"]), split)
    convention = convention_text(tolerance, task.cfg.foreground_min_m).replace("{split}", split)
    click.echo(table + "\n\n" + f"{len(rows['model'])} views. " + convention)
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        doc = dict(results, count=len(rows["model"]), split=split, checkpoint=str(checkpoint),
                   step=int(ckpt["step"]), data=str(data), classical_method=classical_method,
                   depth_tolerance_m=tolerance, convention=convention,
                   paper={n: dict(zip([c[0] for c in COLUMNS], r)) for n, r in PAPER_TABLE_I.items()})
        write_json(out / "metrics.json", _no_nan(doc), indent=2)
        write_text(out / "metrics.md", table + "\n\n" + convention + "\n")
        click.echo(f"rimr: wrote {out / 'metrics.json'}", err=True)
