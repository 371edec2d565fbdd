"""rimr-sim import-captures / export-captures: real DCA1000 captures <-> datasets."""
from __future__ import annotations

from pathlib import Path

import click

from .common import NON_NEGATIVE_INT


@click.command("import-captures")
@click.argument("folder", type=click.Path(path_type=Path))
@click.option("--out", "out", required=True, type=click.Path(path_type=Path), help="dataset folder to write")
@click.option("--overwrite", is_flag=True, help="replace an existing output folder")
def import_captures_command(folder: Path, out: Path, overwrite: bool) -> None:
    """Turn a folder of captures (DCA1000 .bin + sidecar per view, optional depth images, poses,
    listed in FOLDER/captures.toml) into a dataset in the shard format."""
    from rimr.dataset.captures import import_captures
    from rimr.dataset.shards import open_dataset

    path = import_captures(folder, out, overwrite=overwrite)
    ds = open_dataset(path)
    depth = "with depth" if ds.has("camera/depth") else "radar only"
    click.echo(f"wrote {path}: {len(ds)} samples, {depth}, rig {ds.rig.name} ({ds.rig.num_antennas} antennas)")


@click.command("export-captures")
@click.argument("dataset", type=click.Path(path_type=Path))
@click.option("--out", "out", required=True, type=click.Path(path_type=Path), help="capture folder to write")
@click.option("--sample", "samples", multiple=True, type=NON_NEGATIVE_INT, help="sample index (repeatable; default all)")
@click.option("--depth-format", type=click.Choice(["png", "npy"]), default="png", show_default=True)
def export_captures_command(dataset: Path, out: Path, samples: tuple[int, ...], depth_format: str) -> None:
    """Write dataset samples as DCA1000 captures + depth images + poses (what a real rig records)."""
    from rimr.dataset.captures import export_captures

    path = export_captures(dataset, out, list(samples) or None, depth_format=depth_format)
    click.echo(f"wrote {path}")
