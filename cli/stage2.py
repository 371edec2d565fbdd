"""rimr train / predict / evaluate stage2: four depth views -> dense point cloud."""
from __future__ import annotations

import math
from pathlib import Path

import click

from rimr.simulator.errors import RimrError
from rimr.simulator.files import write_json, write_text

from .training import choose_device, progress, resume_and_fit, training_options

#: the paper's Table II (its own data; voxel size and F-score threshold are not stated there)
PAPER_TABLE_II = {
    "3DRIMR cars": {"chamfer_mean": 0.0789, "chamfer_std": 0.0411, "iou_mean": 0.0129, "iou_std": 0.0052,
                    "fscore_mean": 0.0841, "fscore_std": 0.0322},
    "DPN cars": {"chamfer_mean": 0.1164, "chamfer_std": 0.1358, "iou_mean": 0.0121, "iou_std": 0.0061,
                 "fscore_mean": 0.0806, "fscore_std": 0.0389},
    "CLN cars": {"chamfer_mean": 0.1485, "chamfer_std": 0.1843, "iou_mean": 0.0120, "iou_std": 0.0071,
                 "fscore_mean": 0.0809, "fscore_std": 0.0447},  # printed "0.809" in the paper, a typo
    "3DRIMR L-box": {"chamfer_mean": 0.0205, "chamfer_std": 0.0036, "iou_mean": 0.0937, "iou_std": 0.0124,
                     "fscore_mean": 0.5575, "fscore_std": 0.0961},
    "DPN L-box": {"chamfer_mean": 0.0303, "chamfer_std": 0.0265, "iou_mean": 0.0862, "iou_std": 0.0268,
                  "fscore_mean": 0.4808, "fscore_std": 0.1576},
    "CLN L-box": {"chamfer_mean": 0.0367, "chamfer_std": 0.0558, "iou_mean": 0.0845, "iou_std": 0.0281,
                  "fscore_mean": 0.5103, "fscore_std": 0.1774},
}

CENTRES = {"coarse": "the mean of the coarse input (no ground truth in the input)",
           "box": "the true object box centre"}


def convention(centers: set[str]) -> str:
    """How the Stage-2 metrics are computed, for clouds centred as `centers` (task.center) say."""
    where = " / ".join(CENTRES[c] for c in sorted(centers))
    return ("Chamfer: mean nearest-neighbour Euclidean distance output->GT plus GT->output, metres "
            "(paper eq. 4). IoU: hard voxelisation on a grid of cubes of the stated edge with a corner at the "
            "cloud frame's origin, occupied voxels in both / occupied in either. F-score: 2PR/(P+R), precision "
            "= share of output points within the threshold of a GT point, recall the reverse. GT = all "
            f"ground-truth surface points of the sample; all clouds of a sample share one frame, centred on "
            f"{where}; metric scale.")


def _floats(text: str, what: str) -> tuple[float, ...]:
    try:
        vals = tuple(float(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise click.BadParameter(f"{what}: expected comma-separated numbers in metres, got {text!r}") from None
    if not vals or min(vals) <= 0 or not all(math.isfinite(v) for v in vals):
        raise click.BadParameter(f"{what}: need positive sizes in metres, got {text!r}")
    return vals


def _open_data(data: Path, split: str | None, n_points: int, sampling: str, seed: int, gt_points: int | None,
               center: str = "coarse", augment: bool = False):
    from rimr.dataset.stage2 import Stage2Dataset
    ds = Stage2Dataset(data, split=split, n_points=n_points, sampling=sampling, seed=seed, gt_points=gt_points,
                       center=center, augment=augment)
    if len(ds) == 0:
        raise RimrError(f"{data}: no samples in split {split!r}")
    return ds


@click.command("stage2")
@click.option("--variant", default="3drimr", show_default=True,
              help="Method: 3drimr (paper), dpn (no D), cln (no IoU), fold (ours: no D, folding decoder).")
@click.option("--data", required=True, type=click.Path(path_type=Path),
              help="Dataset folder (generated, GT depth) or a Stage-1 prediction folder.")
@training_options
@click.option("--sampling", type=click.Choice(["fps", "random"]), default="fps", show_default=True,
              help="How the union of views is resampled to task.n_points.")
def train_command(variant, data, out, config_name, overrides, resume, max_steps, split, sampling) -> None:
    """Train G_p2p (and D_p2p for adversarial variants) on coarse clouds from four depth views."""
    from rimr.models.config import Config, load_config, parse_override
    from rimr.models.stage2_task import make_task
    from rimr.models.trainer import Trainer, load_checkpoint

    if resume and (out / "checkpoint.pt").is_file():
        ckpt = load_checkpoint(out / "checkpoint.pt")
        config = Config.from_dict(ckpt["config"], str(out / "checkpoint.pt"))
        if config.task.variant != variant:
            raise RimrError(f"{out}: run is variant {config.task.variant!r}, not {variant!r}")
        if overrides:
            config = config.replace(dict(parse_override(o) for o in overrides))
    else:
        config = load_config(config_name, list(overrides) + [f"task.variant={variant}"], stage="stage2")
    t = config.task
    ds = _open_data(data, None if split == "all" else split, t.n_points, sampling, config.train.seed,
                    t.gt_points or None, t.center, t.augment)
    info = {"data": str(data), "split": split, "sampling": sampling, "samples": len(ds)}
    trainer = Trainer(config, ds, out, make_task, data_info=info, rig_json=ds.data.attrs.get("rig"),
                      on_log=progress)
    resume_and_fit(trainer, resume, out / "checkpoint.pt", f"stage2 variant {variant} on {len(ds)} samples",
                   max_steps)


def _batches(ds, batch_size: int):
    from torch.utils.data import DataLoader
    return DataLoader(ds, batch_size=batch_size, shuffle=False, num_workers=0)


def _load(checkpoint: Path, device):
    from rimr.models.stage2_task import generator_from_checkpoint
    from rimr.models.trainer import load_checkpoint
    ckpt = load_checkpoint(checkpoint)
    try:
        G, config = generator_from_checkpoint(ckpt, device)
        return G, config, int(ckpt["step"])
    except RimrError as exc:
        raise RimrError(f"{checkpoint}: {exc}") from None


@click.command("stage2")
@click.option("--checkpoint", required=True, type=click.Path(path_type=Path), help="Stage-2 checkpoint.pt.")
@click.option("--data", required=True, type=click.Path(path_type=Path), help="Dataset or Stage-1 prediction folder.")
@click.option("--out", required=True, type=click.Path(path_type=Path), help="Folder for the PLY files.")
@click.option("--split", default="test", show_default=True, help="Split to predict (train, test, all).")
@click.option("--batch-size", type=int, default=16, show_default=True)
@click.option("--with-input", is_flag=True, help="Also write the coarse input and the GT cloud of each sample.")
@click.option("--figures", type=int, default=0, show_default=True,
              help="Also draw input | output | GT figures (3-D, front, left, top) for the first N samples.")
@click.option("--device", type=click.Choice(["auto", "cpu", "cuda"]), default="auto", show_default=True)
def predict_command(checkpoint, data, out, split, batch_size, with_input, figures, device) -> None:
    """Write one PLY per sample (world frame, metres): the dense cloud G_p2p makes from the four views."""
    from rimr.models.cloud_figures import plot_cloud_rows
    from rimr.models.pointcloud_io import write_ply
    from rimr.models.stage2_task import predict_clouds

    dev = choose_device(device)
    G, config, _ = _load(checkpoint, dev)
    ds = _open_data(data, None if split == "all" else split, config.task.n_points, "fps", 0, None,
                    config.task.center)
    out.mkdir(parents=True, exist_ok=True)
    written = drawn = 0
    for batch in _batches(ds, batch_size):
        pred = predict_clouds(G, batch["coarse"].to(dev)).cpu()
        for b in range(pred.shape[0]):
            i, c = int(batch["index"][b]), batch["center"][b]
            note = f"rimr stage2 {config.task.variant} sample {i}, world frame, metres, {checkpoint}"
            write_ply(out / f"sample-{i:06d}.ply", (pred[b] + c).numpy(), comment=note)
            if with_input:
                write_ply(out / f"sample-{i:06d}-input.ply", (batch["coarse"][b] + c).numpy(), comment=note)
                write_ply(out / f"sample-{i:06d}-gt.ply", (batch["gt"][b] + c).numpy(), comment=note)
            if drawn < figures:
                plot_cloud_rows([{"input": batch["coarse"][b].numpy(), "output": pred[b].numpy(),
                                  "gt": batch["gt"][b].numpy()}], out / f"sample-{i:06d}.png")
                drawn += 1
            written += 1
    click.echo(f"rimr: wrote {written} PLY files to {out}")


def evaluate_clouds(checkpoints: list[Path], data: Path, split: str | None, voxel_sizes, thresholds,
                    batch_size: int = 16, device: str = "auto", output_points: int | None = None) -> dict:
    """Scores of every checkpoint's generator and of the coarse input on one split: a metrics dict.

    output_points: resample every output to this many points first (random, seeded; farthest-point
    sampling would favour outliers), so methods
    with different output sizes are compared at the same density.
    """
    import numpy as np

    from rimr.dataset.stage2 import resample
    from rimr.models.cloud_metrics import score_cloud, summarize
    from rimr.models.stage2_task import predict_clouds

    dev = choose_device(device)
    results, coarse_scores, order, centers = {}, None, [], set()
    for ckpt_path in checkpoints:
        G, config, step = _load(ckpt_path, dev)
        centers.add(config.task.center)
        name = config.task.variant
        if name in results:
            name = f"{name} ({ckpt_path.parent.name})"
        ds = _open_data(data, split, config.task.n_points, "fps", 0, None, config.task.center)
        scores, inputs = [], []
        for batch in _batches(ds, batch_size):
            pred = predict_clouds(G, batch["coarse"].to(dev)).cpu()
            for b in range(pred.shape[0]):
                gt, p = batch["gt"][b], pred[b].numpy()
                if output_points is not None:
                    p = resample(p, output_points, "random", np.random.default_rng(int(batch["index"][b])))
                scores.append(score_cloud(p, gt, voxel_sizes, thresholds))
                if coarse_scores is None:
                    inputs.append(score_cloud(batch["coarse"][b], gt, voxel_sizes, thresholds))
        if coarse_scores is None:
            coarse_scores = (inputs, config.task.n_points)
        results[name] = summarize(scores)
        results[name]["checkpoint"] = str(ckpt_path)
        results[name]["step"] = step
        results[name]["output_points"] = int(output_points or pred.shape[1])
        order.append(name)
    results["coarse_input"] = summarize(coarse_scores[0])
    results["coarse_input"]["n_points"] = coarse_scores[1]
    results["meta"] = {"data": str(data), "split": split or "all", "voxel_sizes_m": list(voxel_sizes),
                       "thresholds_m": list(thresholds), "convention": convention(centers), "methods": order + ["coarse_input"],
                       "output_points": output_points}
    results["paper_table_ii"] = PAPER_TABLE_II
    return results


def markdown_table(results: dict) -> str:
    """The evaluation as a Markdown table, with the paper's Table II beside it."""
    meta = results["meta"]
    vs, ts = meta["voxel_sizes_m"], meta["thresholds_m"]
    head = (["method", "samples", "points", "CD mean (m)", "CD std", "CD median"] + [f"IoU@{v:g} m" for v in vs]
            + [f"F@{t:g} m" for t in ts])
    lines = [f"Stage 2 on {meta['data']} (split {meta['split']})", "",
             "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for name in meta["methods"]:
        r = results[name]
        pts = r.get("output_points", r.get("n_points", ""))
        row = [name, str(r["count"]), str(pts), f"{r['chamfer_m']['mean']:.4f}", f"{r['chamfer_m']['std']:.4f}",
               f"{r['chamfer_m']['median']:.4f}"] + [f"{r['iou'][f'{v:g}']:.4f}" for v in vs] \
            + [f"{r['fscore'][f'{t:g}']:.4f}" for t in ts]
        lines.append("| " + " | ".join(row) + " |")
    lines += ["", "Paper, Table II (its own data; voxel size and F-score threshold not stated):", "",
              "| method | CD avg | CD std | IoU avg | IoU std | F avg | F std |", "|---|---|---|---|---|---|---|"]
    for name, p in PAPER_TABLE_II.items():
        lines.append(f"| {name} | {p['chamfer_mean']:.4f} | {p['chamfer_std']:.4f} | {p['iou_mean']:.4f} | "
                     f"{p['iou_std']:.4f} | {p['fscore_mean']:.4f} | {p['fscore_std']:.4f} |")
    lines += ["", f"Convention: {meta['convention']}", ""]
    return "\n".join(lines)


@click.command("stage2")
@click.option("--checkpoint", "checkpoints", required=True, multiple=True, type=click.Path(path_type=Path),
              help="Stage-2 checkpoint(s); more may follow as arguments.")
@click.argument("more_checkpoints", nargs=-1, type=click.Path(path_type=Path))
@click.option("--data", required=True, type=click.Path(path_type=Path), help="Dataset or Stage-1 prediction folder.")
@click.option("--split", default="test", show_default=True, help="Split to score (train, test, all).")
@click.option("--out", type=click.Path(path_type=Path), default=None,
              help="Write OUT/metrics.json and OUT/metrics.md.")
@click.option("--voxel-sizes", default="0.05,0.1,0.2", show_default=True, help="IoU voxel edges, metres.")
@click.option("--thresholds", default="0.02,0.05,0.1", show_default=True, help="F-score thresholds, metres.")
@click.option("--output-points", type=int, default=None,
              help="Randomly resample every output to this many points (compare at equal density).")
@click.option("--batch-size", type=int, default=16, show_default=True)
@click.option("--device", type=click.Choice(["auto", "cpu", "cuda"]), default="auto", show_default=True)
def evaluate_command(checkpoints, more_checkpoints, data, split, out, voxel_sizes, thresholds, output_points,
                     batch_size, device) -> None:
    """Chamfer, voxel IoU and F-score of each checkpoint and of the coarse input, beside the paper's Table II."""
    results = evaluate_clouds(list(checkpoints) + list(more_checkpoints), data, None if split == "all" else split,
                              _floats(voxel_sizes, "--voxel-sizes"), _floats(thresholds, "--thresholds"),
                              batch_size, device, output_points)
    table = markdown_table(results)
    if out is not None:
        out.mkdir(parents=True, exist_ok=True)
        write_json(out / "metrics.json", results, indent=2)
        write_text(out / "metrics.md", table)
    click.echo(table)
