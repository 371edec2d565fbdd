"""The reproduction report: Tables I and II in the paper's layout, the paper's numbers beside ours,
and figures in the style of the paper's (radar input | Stage-1 output | ground truth; Stage-2 clouds).

Everything here reads files that the pipeline steps wrote (metrics.json, dataset and prediction
shards); nothing is typed in by hand.
"""
from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.figure import Figure

from rimr.dataset.processing import azimuth_sines, radar_cube, range_axis_m
from rimr.dataset.shards import open_dataset
from rimr.simulator.files import atomic_file, write_text

#: the paper's Table I (its own data)
PAPER_TABLE_I = [
    ("3DRIMR-Cars (paper)", ["16 cm", "84 cm", "37 cm", "10 cm", "4.8°", "1.9 %", "15.4 %"]),
    ("3DRIMR-Lbox-scaled (paper)", ["8 cm", "32 cm", "34 cm", "3 cm", "12.4°", "0.2 %", "16.1 %"]),
    ("HawkEye-avg (paper)", ["34 cm", "65 cm", "37 cm", "9 cm", "28.7°", "1.8 %", "12.8 %"]),
]
TABLE_I_COLUMNS = [("ranging_error_m", "Error in Ranging", "m"), ("length_error_m", "Error in Length", "m"),
                   ("width_error_m", "Error in Width", "m"), ("height_error_m", "Error in Height", "m"),
                   ("orientation_error_deg", "Error in Orientation", "deg"),
                   ("fictitious_pct", "% Fictitious Reflections", "%"), ("missed_pct", "% Surface Missed", "%")]
#: the paper's Table II: CD avg, CD std, IoU avg, IoU std, F avg, F std
PAPER_TABLE_II = {
    "cars": [("3DRIMR-Cars (paper)", [0.0789, 0.0411, 0.0129, 0.0052, 0.0841, 0.0322]),
             ("DPN-Cars (paper)", [0.1164, 0.1358, 0.0121, 0.0061, 0.0806, 0.0389]),
             ("CLN-Cars (paper)", [0.1485, 0.1843, 0.0120, 0.0071, 0.0809, 0.0447])],
    "lbox": [("3DRIMR-Lbox (paper)", [0.0205, 0.0036, 0.0937, 0.0124, 0.5575, 0.0961]),
             ("DPN-Lbox (paper)", [0.0303, 0.0265, 0.0862, 0.0268, 0.4808, 0.1576]),
             ("CLN-Lbox (paper)", [0.0367, 0.0558, 0.0845, 0.0281, 0.5103, 0.1774])],
}
VARIANT_LABELS = {"3drimr": "3DRIMR", "dpn": "DPN", "cln": "CLN", "fold": "rimr-fold (ours)"}


def _fmt(value: Any, unit: str) -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return "n/a"
    if unit == "m":
        return f"{value * 100:.1f} cm"
    if unit == "deg":
        return f"{value:.1f}°"
    return f"{value:.1f} %"


def table_i(metrics: dict, experiment: str) -> str:
    """Table I layout; our rows give median (mean) over test views."""
    head = ["Method"] + [c[1] for c in TABLE_I_COLUMNS]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    label = {"cars": "Cars", "lbox": "Lbox"}.get(experiment, experiment)
    for key, name in (("model", f"rimr 3DRIMR-{label}"), ("classical", f"classical ({metrics.get('classical_method', 'cfar')})")):
        if key not in metrics:
            continue
        row = metrics[key]
        cells = [f"{_fmt(row[k]['median'], u)} ({_fmt(row[k]['mean'], u)})" for k, _, u in TABLE_I_COLUMNS]
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    for name, cells in PAPER_TABLE_I:
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def table_ii(metrics: dict, experiment: str, voxel_m: str, threshold_m: str) -> str:
    """Table II layout at one IoU voxel size and one F-score threshold (all of them in metrics.md)."""
    head = ["Method", "CD avg.", "CD std.", f"IoU avg. ({voxel_m} m)", "IoU std.", f"F avg. ({threshold_m} m)", "F std."]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    methods = metrics.get("meta", {}).get("methods") or [k for k in metrics if k not in ("meta", "paper_table_ii")]
    for name in methods:
        r = metrics[name]
        label = "coarse input (union of 4 views)" if name == "coarse_input" else VARIANT_LABELS.get(name, name)
        vals = [r["chamfer_m"]["mean"], r["chamfer_m"]["std"], r["iou"].get(voxel_m), r.get("iou_std", {}).get(voxel_m),
                r["fscore"].get(threshold_m), r.get("fscore_std", {}).get(threshold_m)]
        lines.append(f"| {label} | " + " | ".join("n/a" if v is None else f"{v:.4f}" for v in vals) + " |")
    for name, vals in PAPER_TABLE_II.get(experiment, []):
        lines.append(f"| {name} | " + " | ".join(f"{v:.4f}" for v in vals) + " |")
    return "\n".join(lines)


def stage1_figure(data: Path, pred: Path, path: Path, max_columns: int = 4, split: str = "test") -> Path | None:
    """Radar input (top view: azimuth x range, max over elevation) | Stage-1 output | ground truth, one
    column per test view, like the paper's Fig. of Stage 1 results."""
    ds, pr = open_dataset(data, verify="quick"), open_dataset(pred, verify="quick")
    idx = ds.indices(split) if ds.split is not None else np.arange(len(ds))
    if len(idx) == 0:
        return None
    rig = ds.rig
    az = np.degrees(np.arcsin(np.clip(azimuth_sines(rig), -1, 1)))
    rng = range_axis_m(rig)
    cols = []
    views = rig.views.count
    for i in idx:
        for v in range(views):
            cols.append((int(i), v))
            if len(cols) >= max_columns:
                break
        if len(cols) >= max_columns:
            break
    fig = Figure(figsize=(3.2 * len(cols), 8.4))
    axes = fig.subplots(3, len(cols), squeeze=False)
    for c, (i, v) in enumerate(cols):
        x = ds.read(i, ["radar/if"], view=v)["radar/if"]
        cube = radar_cube(x, rig)  # Az El R
        top = 20 * np.log10(cube.max(axis=1).T / cube.max() + 1e-6)  # R Az
        gt = ds.read(i, ["camera/depth"], view=v)["camera/depth"]
        out = pr.read(i, ["camera/depth"], view=v)["camera/depth"]
        vmax = float(max(gt.max(), out.max(), 1e-3))
        vmin = float(min(gt[gt > 0].min() if (gt > 0).any() else vmax, out[out > 0].min() if (out > 0).any() else vmax))
        axes[0, c].imshow(top, origin="lower", aspect="auto", cmap="inferno", vmin=-40, vmax=0,
                          extent=[az[0], az[-1], rng[0], rng[-1]])
        axes[0, c].set_ylim(max(0.0, vmin - 1.5), min(rng[-1], vmax + 1.5))
        axes[0, c].set_title(f"sample {i} view {v}\nradar (2 snapshots)", fontsize=9)
        axes[0, c].set_xlabel("azimuth [deg]", fontsize=8)
        axes[0, c].set_ylabel("range [m]", fontsize=8)
        for r, (img, title) in enumerate(((out, "Stage-1 output"), (gt, "ground truth")), start=1):
            shown = np.where(img > 0, img, np.nan)
            axes[r, c].imshow(shown, cmap="viridis_r", vmin=vmin, vmax=vmax)
            axes[r, c].set_title(title, fontsize=9)
            axes[r, c].set_xticks([])
            axes[r, c].set_yticks([])
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_file(path) as tmp:
        fig.savefig(tmp, dpi=90, format="png")
    return path


def write_report(out: Path, *, experiment: str, scale: str, command: str, revision: str, steps: dict,
                 eval1: dict, eval2: dict, figures: dict[str, list[Path]], machine: str,
                 libraries: dict[str, str] | None = None, pinning: str = "",
                 voxel_m: str = "0.1", threshold_m: str = "0.05") -> Path:
    """Write out/report.md from the evaluation results and figure paths; `libraries` are the versions
    the results depend on and `pinning` says how they compare with constraints.txt."""
    total = sum(s.get("seconds", 0.0) for s in steps.values())
    versions = ", ".join(f"{k} {v}" for k, v in (libraries or {}).items()) or "not recorded"
    lines = [f"# rimr reproduction: {experiment}, scale {scale}", "",
             f"- command: `{command}`", f"- code revision: `{revision}`", f"- machine: {machine}",
             f"- libraries: {versions}" + (f" ({pinning})" if pinning else ""),
             f"- total time: {total / 60:.1f} min", "",
             "## Table I: Stage 1 (radar cube -> depth image)", "",
             f"Test views: {eval1.get('count', 'n/a')}. Our rows: median (mean).", "",
             table_i(eval1, experiment), "", f"Convention: {eval1.get('convention', '')}", "",
             "## Table II: Stage 2 (four depth views -> point cloud)", "",
             f"Test clouds: {next((v['count'] for k, v in eval2.items() if isinstance(v, dict) and 'count' in v), 'n/a')}"
             " (from Stage-1 predicted depth).", "",
             table_ii(eval2, experiment, voxel_m, threshold_m), "",
             f"Convention: {eval2.get('meta', {}).get('convention', '')} All voxel sizes and thresholds: "
             "`eval2/metrics.md`.", "",
             "The paper's numbers come from its own data (real and synthetic captures we do not have); compare "
             "like with like within our own rows.", "", "## Figures", ""]
    for caption, paths in figures.items():
        for p in paths:
            lines.append(f"![{caption}]({p.relative_to(out).as_posix()})")
            lines.append("")
    lines += ["## Steps", "", "| step | seconds | skipped on this run | code revision of the step |", "|---|---|---|---|"]
    for name, s in steps.items():
        lines.append(f"| {name} | {s.get('seconds', 0.0):.1f} | {'yes' if s.get('skipped') else 'no'} | "
                     f"{str(s.get('revision', 'not recorded'))[:12]} |")
    return write_text(out / "report.md", "\n".join(lines) + "\n")


def load_json(path: Path) -> dict:
    return json.loads(Path(path).read_text())
