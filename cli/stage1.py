"""rimr train / predict / evaluate stage1: radar cube -> depth image (the parts only Stage 1 has)."""
from __future__ import annotations

import math
import time
from pathlib import Path

import click
import numpy as np
from torch.utils.data import Subset

from rimr.dataset.predictions import write_depth_predictions
from rimr.dataset.processing import mirror_asymmetry
from rimr.models.breakdown import grouped, picks, sample_labels
from rimr.models.classical import classical_depth
from rimr.models.depth_metrics import summarize, view_metrics
from rimr.models.report import views_figure
from rimr.models.stage1_task import resize_depth
from rimr.simulator.errors import RimrError
from rimr.simulator.files import write_json, write_text

from .common import NON_NEGATIVE_INT, POSITIVE_INT, finite_float
from .stages import Inference, StageCommands, positive

#: the paper's Table I (medians on its own data; HawkEye's row is the mean of its three settings)
PAPER_TABLE_I = {
    "3DRIMR cars (paper)": [0.16, 0.84, 0.37, 0.10, 4.8, 1.9, 15.4],
    "3DRIMR L-box scaled (paper)": [0.08, 0.32, 0.34, 0.03, 12.4, 0.2, 16.1],
    "HawkEye avg (paper)": [0.34, 0.65, 0.37, 0.09, 28.7, 1.8, 12.8],
}
COLUMNS = [("ranging_error_m", "ranging", "m"), ("length_error_m", "length", "m"), ("width_error_m", "width", "m"),
           ("height_error_m", "height", "m"), ("orientation_error_deg", "orientation", "deg"),
           ("fictitious_pct", "% fictitious", "%"), ("missed_pct", "% missed", "%")]
#: our second convention of the two surface shares: silhouettes only, depth not compared
SILHOUETTE_COLUMNS = [("fictitious_sil_pct", "% fictitious (silhouette)", "%"),
                      ("missed_sil_pct", "% missed (silhouette)", "%")]

#: inference settings of the checkpoint's [task] that predict, evaluate and reconstruct may change
INFERENCE_OPTIONS = [
    click.option("--min-depth-m", type=finite_float(0.0), default=None,
                 help="Predicted depth below this is no surface [default: task.foreground_min_m of the checkpoint]."),
    click.option("--flying-pixel-jump-m", type=finite_float(0.0), default=None,
                 help="Drop predicted silhouette pixels this far in front of a neighbour (0 = off) "
                      "[default: task.flying_pixel_jump_m of the checkpoint]."),
    click.option("--test-time-mirror/--no-test-time-mirror", default=None,
                 help="Also predict from the azimuth-mirrored cube and combine the two (mirror-symmetric rigs) "
                      "[default: task.test_time_mirror of the checkpoint]."),
    click.option("--test-time-range-shift", type=NON_NEGATIVE_INT, default=None,
                 help="Also predict from the cube moved this many range bins nearer and as many farther, each "
                      "depth moved back, and combine all passes (0 = off) "
                      "[default: task.test_time_range_shift of the checkpoint]."),
]
_TASK_OPTIONS = [
    *INFERENCE_OPTIONS,
    click.option("--workers", type=NON_NEGATIVE_INT, default=1, show_default=True, help="DataLoader worker processes."),
]


#: option of INFERENCE_OPTIONS -> the `[task]` key it sets
_SETTING_OF_OPTION = {"min_depth_m": "foreground_min_m", "flying_pixel_jump_m": "flying_pixel_jump_m",
                      "test_time_mirror": "test_time_mirror", "test_time_range_shift": "test_time_range_shift"}


def inference_options(command):
    """Decorator: a command's INFERENCE_OPTIONS (reconstruct's; predict and evaluate get them via the stage)."""
    for option in reversed(INFERENCE_OPTIONS):
        command = option(command)
    return command


def inference_settings(options: dict) -> dict:
    """The `[task]` overrides the INFERENCE_OPTIONS of a command stand for (None = the checkpoint's)."""
    return {key: options[option] for option, key in _SETTING_OF_OPTION.items()}


def used_settings(task) -> dict:
    """The inference settings a task predicts with, as recorded beside its predictions and metrics."""
    return {key: getattr(task.cfg, key) for key in _SETTING_OF_OPTION.values()}


def check_data_rig(task, rig, label) -> None:
    """The test-time mirror needs the data's rig mirror-symmetric too: the checkpoint is checked against
    the data only on the fields its cubes depend on, and the antenna's polarisation is not one of them."""
    problem = task.cfg.test_time_mirror and mirror_asymmetry(rig)
    if problem:
        raise RimrError(f"{label}: the test-time mirror needs a mirror-symmetric rig, but {problem}")


def _model(inference: Inference, checkpoint: Path, data: Path, split: str | None, options: dict):
    """The Stage-1 items of `data`, and the checkpoint, task and G checked against the data's rig."""
    ds = inference.stage.open_data(data, split, None, False, verify=inference.verify)
    if len(ds) == 0:
        raise RimrError(f"{data}: no Stage-1 items in split {split or 'all'!r}")
    ckpt, task, G = inference.load(checkpoint, ds.rig, **inference_settings(options))
    check_data_rig(task, ds.rig, data)
    return ds, ckpt, task, G


def _predicted_depth(inference: Inference, task, G, batch, size: tuple[int, int]) -> np.ndarray:
    """[B, H, W] predicted depth at the camera's size."""
    depth = task.predict(G, batch["cube"].to(inference.device))
    return resize_depth(depth, size).cpu().numpy()


def predict(inference: Inference, checkpoint: Path, data: Path, split: str | None, folder: Path,
            options: dict) -> None:
    ds, ckpt, task, G = _model(inference, checkpoint, data, split, options)
    size = (ds.rig.camera.height, ds.rig.camera.width)
    n_views = max(v for _, v in ds.items) + 1
    by_shard: dict[int, list[int]] = {}
    for k, (i, _) in enumerate(ds.items):
        by_shard.setdefault(ds.data.locate(i)[0], []).append(k)
    done = [0]

    def depth_of_shard(s: int) -> np.ndarray:
        count = ds.data.shard_samples(s)
        depth = np.zeros((count, n_views) + size, np.float32)
        for batch in inference.batches(Subset(ds, by_shard.get(s, [])), options["workers"]):
            pred = _predicted_depth(inference, task, G, batch, size)
            for b in range(pred.shape[0]):
                depth[ds.data.locate(int(batch["index"][b]))[1], int(batch["view"][b])] = pred[b]
        done[0] += len(by_shard.get(s, []))
        click.echo(f"rimr: {ds.data.shard_files[s].name}: {len(by_shard.get(s, []))} views predicted "
                   f"({done[0]}/{len(ds)})", err=True)
        return depth

    # the config as predicted with: the checkpoint's, with the inference settings this command changed
    note = {"checkpoint": str(checkpoint), "step": int(ckpt["step"]), "config": task.config.to_dict(),
            "inference": used_settings(task), "source": str(data)}
    entries = write_depth_predictions(ds.data, folder, depth_of_shard, note)
    click.echo(f"rimr: {len(entries)} shards with {done[0]} predicted depth images")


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


def markdown_table(results: dict) -> str:
    cols = COLUMNS + SILHOUETTE_COLUMNS
    head = "| method | " + " | ".join(c[1] for c in cols) + " |"
    lines = [head, "|" + "---|" * (len(cols) + 1)]
    for name, summary in results.items():
        cells = [f"{_fmt(summary[k]['median'], u)} ({_fmt(summary[k]['mean'], u)})" for k, _, u in cols]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    for name, row in PAPER_TABLE_I.items():
        lines.append(f"| {name} | " + " | ".join(_fmt(v, u) for v, (_, _, u) in zip(row, COLUMNS))
                     + " | n/a" * len(SILHOUETTE_COLUMNS) + " |")
    return "\n".join(lines)


def convention_text(tolerance: float, fg_min: float, split: str) -> str:
    return (f"Median (mean) over views of the {split} split. Foreground = depth > 0; predictions below "
            f"{fg_min:g} m count as no surface. Ranging: |closest predicted - closest true range| from the "
            "sensor. Length/width/height/orientation: minimum-area ground-plane rectangle and z extent of the "
            "back-projected world points, prediction vs truth of the same view; yaw modulo 180 deg. "
            f"% fictitious / % missed: predicted / true foreground pixels with no match (a match = both have a "
            f"surface and depths within {tolerance:g} m); (silhouette): the same with any two surfaces matching, "
            "depth not compared. Paper rows: its own data (medians), for reference only.")


#: how evaluate ranks views for its figures: the share of surface the prediction gets wrong
FIGURE_SCORE = "fictitious_pct + missed_pct"
FIGURE_VIEWS = 4


def evaluate(inference: Inference, checkpoints: list[Path], data: Path, split: str | None, folder: Path | None,
             options: dict) -> None:
    tolerance = positive(options["tolerance"], "--tolerance")
    (checkpoint,) = checkpoints
    ds, ckpt, task, G = _model(inference, checkpoint, data, split, options)
    rig, size = ds.rig, (ds.rig.camera.height, ds.rig.camera.width)
    max_items = options["max_items"]
    subset = Subset(ds, range(min(len(ds), max_items))) if max_items else ds
    rows = {"model": [], "classical": []}
    scored: list[tuple[int, int, np.ndarray]] = []  #: (sample, view, prediction) of every model row
    t0, seen = time.perf_counter(), 0
    for batch in inference.batches(subset, options["workers"]):
        pred = _predicted_depth(inference, task, G, batch, size)
        for b in range(pred.shape[0]):
            gt, k, pose = (batch[key][b].numpy() for key in ("depth", "intrinsics", "sensor_to_world"))
            classical = classical_depth(batch["cube"][b].numpy(), rig, k, *size, method=options["classical_method"])
            m, c = view_metrics(pred[b], gt, k, pose, tolerance), view_metrics(classical, gt, k, pose, tolerance)
            if m is not None:  # None: no true foreground, for both alike
                rows["model"].append(m)
                rows["classical"].append(c)
                scored.append((int(batch["index"][b]), int(batch["view"][b]), pred[b]))
        seen += pred.shape[0]
        click.echo(f"rimr: scored {seen}/{len(subset)} views ({time.perf_counter() - t0:.0f} s)", err=True)
    shown_split = split or "all"
    if not rows["model"]:
        raise RimrError(f"{data}: no view of split {shown_split!r} has ground-truth foreground")
    results = {"model": summarize(rows["model"]), "classical": summarize(rows["classical"])}
    names = {f"rimr model (step {ckpt['step']})": results["model"],
             f"classical ({options['classical_method']})": results["classical"]}
    labels = sample_labels(ds.data, [i for i, _, _ in scored])
    row_labels = [labels[i] for i, _, _ in scored]
    groups = {name: grouped(rows[name], row_labels, summarize) for name in rows}
    table = markdown_table(names)
    convention = convention_text(tolerance, task.cfg.foreground_min_m, shown_split)
    breakdown = breakdown_tables(groups["model"], groups["classical"])
    click.echo(table + "\n\n" + f"{len(rows['model'])} views. " + convention)
    if folder is not None:
        score = [r["fictitious_pct"] + r["missed_pct"] for r in rows["model"]]
        chosen = picks(score, FIGURE_VIEWS)
        figures = {}
        for kind, positions in chosen.items():
            cols = [(ds.data, scored[p][0], scored[p][1], scored[p][2],
                     f"{row_labels[p][0]}: {score[p]:.0f} % wrong") for p in positions]
            if cols:
                figures[kind] = views_figure(cols, folder / f"{kind}-views.png").name
        doc = dict(results, count=len(rows["model"]), split=shown_split, checkpoint=str(checkpoint),
                   step=int(ckpt["step"]), inference=used_settings(task), data=str(data),
                   classical_method=options["classical_method"],
                   depth_tolerance_m=tolerance, convention=convention,
                   per_category=groups["model"]["per_category"], per_mesh=groups["model"]["per_mesh"],
                   classical_per_category=groups["classical"]["per_category"],
                   figures=dict(figures, score=FIGURE_SCORE,
                                views={k: [[scored[p][0], scored[p][1], row_labels[p][0]] for p in v]
                                       for k, v in chosen.items()}),
                   paper={n: dict(zip([c[0] for c in COLUMNS], r)) for n, r in PAPER_TABLE_I.items()})
        write_json(folder / "metrics.json", _no_nan(doc), indent=2)
        figure_lines = [f"![{k} views]({v})" for k, v in figures.items()]
        write_text(folder / "metrics.md", "\n\n".join([table, convention, breakdown,
                                                        f"Figures: the {FIGURE_VIEWS} worst views and the "
                                                        f"{FIGURE_VIEWS} nearest the median by {FIGURE_SCORE}.",
                                                        *figure_lines]) + "\n")


def breakdown_tables(model: dict, classical: dict) -> str:
    """Per-category and per-mesh medians of the model (and the classical baseline per category)."""
    cols = COLUMNS + SILHOUETTE_COLUMNS
    head = "| {} | views | " + " | ".join(c[1] for c in cols) + " |"
    out = []
    for level, title in (("per_category", "category"), ("per_mesh", "mesh")):
        lines = [f"Medians per {title} (model" + (", then the classical baseline)" if level == "per_category" else ")"),
                 "", head.format(title), "|" + "---|" * (len(cols) + 2)]
        for source, tag in ((model, ""), (classical, " (classical)")) if level == "per_category" else ((model, ""),):
            for name, s in source[level].items():
                cells = [_fmt(s[k]["median"], u) for k, _, u in cols]
                lines.append(f"| {name}{tag} | {s['count']} | " + " | ".join(cells) + " |")
        out.append("\n".join(lines))
    return "\n\n".join(out)


COMMANDS = StageCommands(
    stage="stage1",
    predict=predict, predict_options=_TASK_OPTIONS,
    predict_help="Write predicted depth for every sample and view as a dataset in the shard format.\n\n"
                 "The folder mirrors the --data folder's shards and split, with `camera/depth` replaced by predictions at "
                 "the camera's resolution, the pose, intrinsics, object and sample groups copied, and no radar "
                 "group (dataset/predictions.py).",
    evaluate=evaluate,
    evaluate_options=[
        click.option("--classical", "classical_method", type=click.Choice(["cfar", "threshold"]), default="cfar",
                     show_default=True, help="How the classical baseline detects peaks."),
        click.option("--tolerance", type=float, default=0.2, show_default=True,
                     help="Depth agreement [m] for a pixel to count as matched."),
        click.option("--max-items", type=POSITIVE_INT, default=None, help="Score only the first N views."),
        *_TASK_OPTIONS],
    evaluate_help="HawkEye's metrics for the model and the classical CFAR baseline, beside the paper's rows.",
)
