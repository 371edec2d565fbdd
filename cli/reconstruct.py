"""rimr reconstruct: four radar captures -> Stage 1 depth views -> Stage 2 dense point cloud (PLY).

The inference path of a user with a real IWR6843ISK: INPUT is a capture folder (`captures.toml` with
four DCA1000 `.bin` + sidecar files and the sensor poses, see `rimr-sim import-captures`) or a dataset
folder with `--sample I`. No ground truth is used: the cloud is centred on the mean of the coarse
(back-projected) points, not on the object box.
"""
from __future__ import annotations

import json
import tempfile
from pathlib import Path

import click
import numpy as np
import torch
from matplotlib.figure import Figure

from rimr.dataset.captures import CAPTURES_FILE, import_captures
from rimr.dataset.processing import radar_cube
from rimr.dataset.shards import open_dataset
from rimr.dataset.stage1 import normalize_cube
from rimr.dataset.stage2 import coarse_points, item_rng, resample
from rimr.models.device import DEVICES, choose_device
from rimr.models.pointcloud_io import write_ply
from rimr.models.stage1_task import resize_depth
from rimr.models.stages import get_stage, load_checkpoint
from rimr.simulator.errors import RimrError
from rimr.simulator.files import atomic_file

from .common import NON_NEGATIVE_INT
from .stage1 import check_data_rig, inference_options, inference_settings


def reconstruct_sample(stage1_ckpt: Path, stage2_ckpt: Path, data: Path, sample: int, device: str = "auto",
                       seed: int = 0, label: str | Path | None = None,
                       stage1_settings: dict | None = None) -> dict[str, np.ndarray]:
    """{"points" [m, 3], "coarse" [n, 3], "depth" [V, H, W]} in the world frame (metres) for one sample.

    The Stage-1 checkpoint is checked against the data's rig (every field its cubes depend on), and
    the sample must hold one view per view of the rig Stage 1 was trained with. Messages name
    `label` (what the user gave, e.g. a capture folder imported to `data`) or else `data`.
    `stage1_settings`: Stage-1 inference settings of `[task]` to change (None values: the checkpoint's)."""
    label = label or data
    dev = choose_device(device)
    ds = open_dataset(data)
    if not 0 <= sample < len(ds):
        raise RimrError(f"{label}: --sample {sample} out of range (0..{len(ds) - 1})")
    rig = ds.rig
    stage1, stage2 = get_stage("stage1"), get_stage("stage2")
    ckpt1 = load_checkpoint(stage1_ckpt, stage="stage1", rig=rig)
    task, G1 = stage1.load_generator(ckpt1, dev, str(stage1_ckpt), **(stage1_settings or {}))
    check_data_rig(task, rig, label)
    task2, G2 = stage2.load_generator(load_checkpoint(stage2_ckpt, stage="stage2", rig=rig), dev, str(stage2_ckpt))

    rec = ds.read(sample, ["radar/if", "pose/sensor_to_world"])
    views = len(rec["radar/if"])
    trained = json.loads(ckpt1["rig"]).get("views", {}).get("count") if ckpt1.get("rig") else None
    if trained is not None and views != trained:
        raise RimrError(f"{label}: sample {sample} has {views} views; the models were trained on {trained}")
    cubes = np.stack([normalize_cube(np.asarray(radar_cube(x, rig), np.float32)) for x in rec["radar/if"]])
    depth = task.predict(G1, torch.from_numpy(cubes).to(dev))
    depth = resize_depth(depth, (rig.camera.height, rig.camera.width)).cpu().numpy()  # V H W
    union = coarse_points(depth, rig.camera.intrinsics, np.asarray(rec["pose/sensor_to_world"], float))
    if len(union) == 0:
        raise RimrError(f"{label}: sample {sample}: Stage 1 found no surface in any view")
    center = union.mean(axis=0)
    coarse = resample(union - center, task2.cfg.n_points, "fps", item_rng(seed, sample))
    points = task2.predict(G2, torch.from_numpy(coarse)[None].to(dev))[0].cpu().numpy()
    return {"points": points + center, "coarse": coarse + center, "depth": depth, "center": center}


@click.command("reconstruct")
@click.option("--stage1", "stage1_ckpt", required=True, type=click.Path(path_type=Path), help="Stage-1 checkpoint.pt.")
@click.option("--stage2", "stage2_ckpt", required=True, type=click.Path(path_type=Path), help="Stage-2 checkpoint.pt.")
@click.option("--input", "input_path", required=True, type=click.Path(path_type=Path),
              help="A capture folder (captures.toml) or a dataset folder.")
@click.option("--sample", type=NON_NEGATIVE_INT, default=0, show_default=True, help="Sample index in the input.")
@click.option("--out", required=True, type=click.Path(path_type=Path), help="PLY file to write.")
@click.option("--preview", type=click.Path(path_type=Path), default=None, help="PNG of depth views and clouds.")
@click.option("--device", type=click.Choice(DEVICES), default="auto", show_default=True)
@inference_options
def reconstruct_command(stage1_ckpt, stage2_ckpt, input_path, sample, out, preview, device, **stage1_options) -> None:
    """Reconstruct a dense point cloud from four radar captures with trained Stage-1 and Stage-2 models.

    Give Stage 1 the inference settings its Stage-2 model was trained on (a reproduction plan's
    predict-stage1 step: e.g. --test-time-mirror for `rimr reproduce cars --scale medium`)."""
    for p in (stage1_ckpt, stage2_ckpt):
        if not p.is_file():
            raise RimrError(f"{p}: checkpoint not found")
    for path, suffix, option in ((out, ".ply", "--out"), (preview, ".png", "--preview")):
        if path is not None and path.suffix.lower() != suffix:
            raise RimrError(f"{path}: {option} must be a {suffix} file")
    with tempfile.TemporaryDirectory(prefix="rimr-reconstruct-") as tmp:
        data = input_path
        if (input_path / CAPTURES_FILE).is_file():
            data = import_captures(input_path, Path(tmp) / "captures")
        elif not (input_path / "manifest.json").is_file():
            raise RimrError(f"{input_path}: neither a capture folder ({CAPTURES_FILE}) nor a dataset (manifest.json)")
        result = reconstruct_sample(stage1_ckpt, stage2_ckpt, data, sample, device, label=input_path,
                                    stage1_settings=inference_settings(stage1_options))
    out.parent.mkdir(parents=True, exist_ok=True)
    write_ply(out, result["points"].astype(np.float32),
              comment=f"rimr reconstruct, world frame, metres, from {input_path} sample {sample}")
    if preview is not None:
        try:
            _preview(result, preview)
        except BaseException:  # the command writes both files or neither
            out.unlink(missing_ok=True)
            raise
    click.echo(f"rimr: wrote {out} ({len(result['points'])} points)")
    if preview is not None:
        click.echo(f"rimr: wrote {preview}")


def _preview(result: dict, path: Path) -> None:
    depth = result["depth"]
    views = len(depth)
    fig = Figure(figsize=(3.0 * max(views, 2), 6.4))
    for v in range(views):
        ax = fig.add_subplot(2, max(views, 2), v + 1)
        ax.imshow(np.where(depth[v] > 0, depth[v], np.nan), cmap="viridis_r")
        ax.set_title(f"Stage-1 depth, view {v}", fontsize=9)
        ax.set_xticks([])
        ax.set_yticks([])
    for k, (key, title) in enumerate((("coarse", f"coarse input ({views} views)"), ("points", "Stage-2 output"))):
        ax = fig.add_subplot(2, 2, 3 + k, projection="3d")
        p = result[key]
        ax.scatter(p[:, 0], p[:, 1], p[:, 2], s=1, c=p[:, 2], cmap="viridis")
        ax.set_title(title, fontsize=9)
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
        ax.set_zlabel("z [m]")
        ax.set_box_aspect(np.maximum(np.ptp(p, axis=0), 1e-3))
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_file(path) as tmp:
        fig.savefig(tmp, dpi=90, format="png")
