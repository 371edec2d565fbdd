"""rimr-sim generate / merge / inspect / preview: make, join, check and look at datasets."""
from __future__ import annotations

import os
import sys
import time
from pathlib import Path

import click

from rimr.simulator.errors import RimrError

from .common import NON_NEGATIVE_INT, POSITIVE_INT, finite_float, mesh_override_options, raise_if_interrupted


class _Progress:
    """tqdm on stderr with rate and ETA; plain lines when stderr is not a terminal.

    The rate counts from the first finished sample, so the workers' start-up (imports, scene
    set-up) does not enter the ETA; the first line says how long the start took."""

    def __init__(self, total: int, desc: str):
        from tqdm import tqdm

        self.bar = tqdm(total=total, desc=desc, unit="sample", file=sys.stderr, dynamic_ncols=True,
                        mininterval=1.0, disable=None if sys.stderr.isatty() else True)
        self.plain = not sys.stderr.isatty()
        self.total, self.done, self.t0, self.last = total, 0, time.monotonic(), 0.0
        self.first: float | None = None  #: when the first sample finished

    def __call__(self, n: int) -> None:
        raise_if_interrupted()
        self.bar.update(n)
        self.done += n
        now = time.monotonic()
        if self.first is None:
            self.first, self.last = now, now
            if self.plain:
                click.echo(f"rimr-sim: {self.done}/{self.total} samples, first after {now - self.t0:.1f} s "
                           "(start-up included)", err=True)
            return
        if self.plain and (now - self.last > 10.0 or self.done == self.total):
            rate = (self.done - 1) / max(now - self.first, 1e-9)  # samples since the first one
            eta = (self.total - self.done) / rate if rate > 0 else float("inf")
            click.echo(f"rimr-sim: {self.done}/{self.total} samples, {rate:.2f} samples/s, "
                       f"ETA {eta:.0f} s", err=True)
            self.last = now

    def close(self) -> None:
        self.bar.close()


@click.command("generate")
@click.option("--meshes", "meshes", multiple=True, type=click.Path(path_type=Path),
              help="Mesh files or folders (a folder's meshes.toml lists its meshes); repeatable.")
@click.argument("more_meshes", nargs=-1, type=click.Path(path_type=Path))
@click.option("--out", required=True, type=click.Path(path_type=Path), help="Dataset folder to write.")
@click.option("--orientations", type=POSITIVE_INT, default=None,
              help="Poses per mesh [default: 4; 500 with --split paper].")
@click.option("--views", type=POSITIVE_INT, default=None, help="Radar+camera views per sample [default: the rig's].")
@click.option("--rig", default="3drimr-2snap", show_default=True, help="Rig preset or TOML file.")
@click.option("--scenario", default="cars", show_default=True, help="Scenario preset or TOML file.")
@click.option("--seed", type=NON_NEGATIVE_INT, default=0, show_default=True)
@click.option("--workers", type=POSITIVE_INT, default=None,
              help="Worker processes [default: the usable CPUs, at most 8].")
@click.option("--shard-size", type=POSITIVE_INT, default=16, show_default=True,
              help="Samples per shard (the unit of resume).")
@click.option("--quality", type=click.Choice(["draft", "default", "high"]), default="default",
              show_default=True, help="Ray density and bounces.")
@click.option("--backend", type=click.Choice(["embree", "mitsuba"]), default="embree", show_default=True,
              help="Ray-cast library of the radar tracer and the depth camera (Mitsuba: cuda on a GPU, else llvm).")
@click.option("--yaws", type=click.Choice(["spread", "random"]), default="spread", show_default=True,
              help="Orientation yaws: spread = the same evenly spread yaws for every mesh; random = each "
                   "sample's own seeded yaw, so many meshes with few orientations each fill the turn.")
@click.option("--num-shards", type=POSITIVE_INT, default=1, show_default=True,
              help="Split the run into K parts (e.g. one per machine) ...")
@click.option("--shard-index", type=NON_NEGATIVE_INT, default=0, show_default=True, help="... and make part I.")
@click.option("--split", "split_preset", type=click.Choice(["paper"]), default=None,
              help="Train/test split preset: paper = 300 train + 200 test orientations per mesh.")
@click.option("--test-fraction", type=finite_float(0.0, 1.0, max_open=True), default=0.2, show_default=True,
              help="Share of orientations in the test split (without --split).")
@click.option("--cache-cubes", is_flag=True, help="Also store radar cubes (float16, about 2 MB per view).")
@click.option("--sar-reference", is_flag=True,
              help="Also store the full-scale 3drimr-sar IF as radar_sar/* (about 3 MB per view).")
@click.option("--gt-points", type=POSITIVE_INT, default=4096, show_default=True, help="GT surface points per sample.")
@mesh_override_options
def generate_command(meshes, more_meshes, out, orientations, views, rig, scenario, seed, workers, shard_size,
                     quality, backend, yaws, num_shards, shard_index, split_preset, test_fraction, cache_cubes, sar_reference,
                     gt_points, category, scale_to_m, up, forward) -> None:
    """Simulate a dataset: radar IF, depth images and GT clouds for every mesh and orientation.

    Rerunning the same command resumes; a folder made with other settings is refused.
    """
    from rimr.dataset.generate import build_config, older_shards, plan_run, run_plan
    from rimr.simulator.provenance import code_revision

    if workers is None:
        workers = max(1, min(8, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity")
                             else os.cpu_count() or 1))
    paths = list(meshes) + list(more_meshes)
    if not paths:
        raise click.UsageError("give at least one mesh file or folder with --meshes")
    config = build_config(paths, orientations=orientations, views=views, rig=rig, scenario=scenario,
                          seed=seed, quality=quality, shard_size=shard_size, split=split_preset,
                          test_fraction=None if split_preset else test_fraction, cache_cubes=cache_cubes,
                          sar_reference=sar_reference, gt_points=gt_points,
                          mesh_overrides={"category": category, "scale_to_m": scale_to_m, "up": up,
                                          "forward": forward}, backend=backend, yaws=yaws)
    plan = plan_run(config, out, num_shards=num_shards, shard_index=shard_index)
    labels = set(config.split_labels())
    for split in ("train", "test"):
        if split not in labels:
            click.echo(f"rimr-sim: warning: the {split} split is empty ({config.orientations} orientations, "
                       f"{len(config.test_orientations)} of them test): training and evaluation need both; use "
                       "more --orientations or another --test-fraction", err=True)
    n_views = config.rig.views.count
    click.echo(f"rimr-sim: {len(config.meshes)} meshes x {config.orientations} orientations x {n_views} views "
               f"= {config.num_samples} samples in {config.num_shards} shards (config {config.config_hash[:12]})",
               err=True)
    click.echo(f"rimr-sim: {workers} worker process{'es' if workers > 1 else ''}", err=True)
    if plan.done:
        click.echo(f"rimr-sim: resuming, {len(plan.done)} of {len(plan.shards)} shards already done", err=True)
        for rev, js in older_shards(plan).items():
            click.echo(f"rimr-sim: warning: {len(js)} kept shard(s) were written by code revision {rev[:12]}, "
                       f"this is {code_revision()[:12]}: same config, but this code may give other bytes; "
                       "delete them to remake them", err=True)
    bar = _Progress(plan.samples_todo, "generate")
    t0 = time.monotonic()
    try:
        written = run_plan(plan, workers=workers, progress=bar)
    finally:
        bar.close()
    dt = time.monotonic() - t0
    n = sum(len(config.shard_range(int(p.stem.split("-")[1]))) for p in written)
    rate = f", {n / dt:.2f} samples/s" if n and dt > 0 else ""
    click.echo(f"rimr-sim: wrote {len(written)} shards ({n} samples) to {out} in {dt:.1f} s{rate}", err=True)


@click.command("merge")
@click.argument("parts", nargs=-1, required=True, type=click.Path(path_type=Path))
@click.option("--out", required=True, type=click.Path(path_type=Path),
              help="Merged dataset folder (may be one of the parts).")
def merge_command(parts, out) -> None:
    """Join the parts of a run split with --num-shards into one dataset (manifest.json)."""
    from rimr.dataset.generate import merge_datasets

    data = merge_datasets(parts, out)
    done = {e["index"] for e in data["shards"]}
    missing = sorted(set(data.get("expected_shards", [])) - done)
    click.echo(f"merged {len(done)} shards, {data['num_samples']} samples into {out}")
    if missing:
        click.echo(f"still missing {len(missing)} shards: {missing[:10]}{' ...' if len(missing) > 10 else ''}")
        sys.exit(1)


@click.command("inspect")
@click.argument("dataset", type=click.Path(path_type=Path))
@click.option("--quick", is_flag=True, help="Skip the sha256 of every shard and the scan of every value.")
def inspect_command(dataset, quick) -> None:
    """Summarise and validate a dataset; exits non-zero on a missing or corrupt shard."""
    from rimr.dataset.preview import describe

    text, problem = describe(dataset, verify="quick" if quick else "checksum")
    click.echo(text)
    if problem is not None:
        raise RimrError(problem)


@click.command("preview")
@click.argument("dataset", type=click.Path(path_type=Path))
@click.option("--sample", "index", type=NON_NEGATIVE_INT, default=0, show_default=True, help="Sample index.")
@click.option("--out", required=True, type=click.Path(path_type=Path), help="PNG file to write.")
@click.option("--parts", is_flag=True,
              help="Instead: split each view's cube into single-bounce, multipath and diffraction parts "
                   "(traces the sample again; needs --meshes).")
@click.option("--meshes", "mesh_paths", multiple=True, type=click.Path(path_type=Path),
              help="With --parts: mesh files or folders holding the dataset's meshes (found by content).")
def preview_command(dataset, index, out, parts, mesh_paths) -> None:
    """One picture of a sample: rig layout, radar cubes, depth images, GT and back-projected clouds;
    with --parts, the radar cubes split by how the paths scattered."""
    from rimr.dataset.preview import preview, preview_parts

    if out.suffix.lower() != ".png":
        raise RimrError(f"{out}: --out must be a .png file")
    if mesh_paths and not parts:
        raise RimrError("--meshes is only used with --parts")
    if parts:
        if not mesh_paths:
            raise RimrError("--parts needs --meshes: the folder or files of the dataset's meshes")
        preview_parts(dataset, index, out, list(mesh_paths))
    else:
        preview(dataset, index, out)
    click.echo(f"wrote {out}")


COMMANDS = (generate_command, merge_command, inspect_command, preview_command)
