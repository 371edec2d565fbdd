"""rimr reproduce cars|lbox: dataset -> Stage 1 -> Stage-1 predictions -> Stage-2 variants -> report.

Each step runs one of the project's own commands in this process, so the pipeline is exactly what a
user would type. A step is skipped when it finished before with the same arguments (the step's hash
covers its arguments and the hashes of the steps it reads); an interrupted step resumes (generation
from its manifest, training from its checkpoint); a step whose arguments changed is rerun from scratch.
"""
from __future__ import annotations

import hashlib
import json
import os
import platform
import shlex
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

import click

from rimr.dataset.generate.config import DEFAULT_YAWS, YAWS
from rimr.models.report import (learning_curves_figure, load_json, side_by_side_figure, stage1_figure,
                                write_report)
from rimr.models.stage2_networks import VARIANTS
from rimr.models.stages import load_config
from rimr.simulator.errors import RimrError
from rimr.simulator.files import write_json
from rimr.simulator.presets import PresetKind, build_dataclass, load
from rimr.simulator.provenance import (BACKEND_LIBRARIES, CONSTRAINTS_FILE, REPO_ROOT, SHARD_LIBRARIES,
                                       TRAINING_LIBRARIES, code_revision, constraint_differences, library_versions)

from .common import NON_NEGATIVE_INT, POSITIVE_INT
from .sim import cli as sim_cli

EXPERIMENTS = ("cars", "lbox")
SCALES = ("smoke", "small", "medium", "paper")
STATE_FILE = "steps.json"


@dataclass(frozen=True)
class StagePlan:
    """How the plan trains one stage (the `[stage1]` and `[stage2]` tables)."""

    config: str  #: training config preset or file
    steps: int = 0  #: stop after this many steps; 0 = the config's epochs
    set: tuple[str, ...] = ()  #: `--set KEY=VALUE` overrides
    #: Stage 1 only: `--flying-pixel-jump-m` of its predict and evaluate steps (None = the checkpoint's)
    flying_pixel_jump_m: float | None = None
    #: Stage 1 only: `--test-time-mirror` of its predict and evaluate steps (None = the checkpoint's)
    test_time_mirror: bool | None = None
    #: Stage 1 only: `--test-time-range-shift` of its predict and evaluate steps (None = the checkpoint's)
    test_time_range_shift: int | None = None

    def __post_init__(self) -> None:
        if self.steps < 0:
            raise RimrError(f"steps must be >= 0, got {self.steps}")


@dataclass(frozen=True)
class ReproducePlan:
    """What `rimr reproduce EXPERIMENT --scale SCALE` generates and trains (cli/presets/*.toml)."""

    meshes: str  #: mesh folder, relative to the repository root or the current folder
    scenario: str
    rig: str
    quality: str
    orientations: int
    stage1: StagePlan
    stage2: StagePlan
    variants: tuple[str, ...]
    test_fraction: float | None = None  #: share of orientations in the test split ...
    split: str | None = None  #: ... or a split preset (exactly one of the two)
    eval_max_views: int = 0  #: Stage-1 evaluation on at most this many views; 0 = all
    #: > 0: the `meshes` step makes this many procedural cars (`rimr-sim assets cars`) and the dataset is
    #: made of them instead of `meshes`
    procedural_cars: int = 0
    mesh_seed: int = 1  #: their seed: car i is make_car(type, seed=[mesh_seed, i])
    #: meshes no training set holds (relative to the repository root or the current folder), evaluated
    #: beside the test split; "" = none. A folder that is absent skips those rows with a note.
    unseen_meshes: str = ""
    unseen_orientations: int = 4  #: orientations per unseen mesh, spread evenly over the turn
    #: how the dataset's orientations become yaws (`rimr-sim generate --yaws`): "spread" or "random"
    yaws: str = DEFAULT_YAWS
    #: the split Stage 1 and Stage 2 train on: "train", or "fit" (train less the validation split
    #: carved out of it, which then gives the learning curves)
    train_split: str = "train"

    def __post_init__(self) -> None:
        if (self.split is None) == (self.test_fraction is None):
            raise RimrError(f"give exactly one of split and test_fraction, got {self.split!r} and "
                            f"{self.test_fraction!r}")
        for key in ("flying_pixel_jump_m", "test_time_mirror", "test_time_range_shift"):
            if getattr(self.stage2, key) is not None:
                raise RimrError(f"stage2.{key}: only Stage 1 predicts depth")
        if not self.variants:
            raise RimrError("variants: name at least one Stage-2 variant")
        if self.train_split not in ("train", "fit"):
            raise RimrError(f"train_split: 'train' or 'fit', got {self.train_split!r}")
        if self.yaws not in YAWS:
            raise RimrError(f"yaws: {' or '.join(repr(y) for y in YAWS)}, got {self.yaws!r}")
        if self.procedural_cars < 0 or self.unseen_orientations < 1:
            raise RimrError("procedural_cars must be >= 0 and unseen_orientations >= 1")

    def stage(self, name: str) -> StagePlan:
        return {"stage1": self.stage1, "stage2": self.stage2}[name]


#: the reproduction plans shipped in cli/presets/, named EXPERIMENT-SCALE
PLANS = PresetKind("reproduction plan", "rimr.cli")


def load_plan(experiment: str, scale: str) -> ReproducePlan:
    data, source = load(PLANS, f"{experiment}-{scale}")
    return build_dataclass(ReproducePlan, data, source)


def _resolve_meshes(value: str) -> Path:
    for base in (Path.cwd(), REPO_ROOT):
        if (base / value).exists():
            return (base / value).resolve()
    raise RimrError(f"{value}: mesh folder not found (looked in {Path.cwd()} and {REPO_ROOT}); pass --meshes")


def _machine() -> str:
    import torch
    dev = torch.cuda.get_device_name(0) if torch.cuda.is_available() else "CPU only"
    return f"{platform.machine()}, {os.cpu_count()} cores, torch {torch.__version__}, {dev}"


class Steps:
    """The step ledger in OUT/steps.json: hash, seconds, outputs of every finished step."""

    def __init__(self, out: Path) -> None:
        self.path = out / STATE_FILE
        self.state: dict[str, dict] = json.loads(self.path.read_text()) if self.path.is_file() else {}
        self.this_run: dict[str, dict] = {}

    def _save(self) -> None:
        write_json(self.path, self.state, indent=1, sort_keys=True)

    def run(self, name: str, args: list[str], upstream: list[str], outputs: list[Path],
            action: Callable[[bool], None], inputs: Any = None) -> str:
        """Run `action(resume)` unless the step finished with this hash; returns the step hash.

        The hash covers the arguments, the hashes of the upstream steps and `inputs` (what the
        arguments name but do not spell out, e.g. the resolved training config of a preset name, so an
        edited preset retrains)."""
        key = [name, args, [self.state.get(u, {}).get("hash") for u in upstream]]
        if inputs is not None:
            key.append(inputs)
        digest = hashlib.sha256(json.dumps(key, sort_keys=True, default=str).encode()).hexdigest()[:16]
        done = self.state.get(name)
        if done and done.get("finished") and done.get("hash") == digest and all(p.exists() for p in outputs):
            click.echo(f"rimr reproduce: {name}: up to date, skipped", err=True)
            self.this_run[name] = {"seconds": done.get("seconds", 0.0), "skipped": True,
                                   "revision": done.get("revision", "not recorded")}
            return digest
        resume = bool(done and done.get("hash") == digest and done.get("started"))
        if done and done.get("hash") != digest:  # arguments or inputs changed: start this step afresh
            for p in outputs:
                if p.is_dir():
                    shutil.rmtree(p)
                elif p.exists():
                    p.unlink()
        self.state[name] = {"hash": digest, "started": True, "args": args}
        self._save()
        click.echo(f"rimr reproduce: {name}: {'resuming' if resume else 'running'}: {shlex.join(args)}", err=True)
        t0 = time.perf_counter()
        action(resume)
        seconds = time.perf_counter() - t0 + (done.get("seconds", 0.0) if resume and done else 0.0)
        self.state[name] = {"hash": digest, "finished": True, "seconds": seconds, "args": args,
                            "revision": code_revision(mark_changes=True)}
        self._save()
        self.this_run[name] = {"seconds": seconds, "skipped": False, "revision": self.state[name]["revision"]}
        return digest


def _pinning(libraries: dict[str, str]) -> str:
    """How the installed libraries compare with constraints.txt, in words (for the log and report)."""
    if not CONSTRAINTS_FILE.is_file():
        return f"not checked ({CONSTRAINTS_FILE.name} is not beside the code: not a checkout)"
    differ = constraint_differences(libraries)
    return f"differ from {CONSTRAINTS_FILE.name}: " + ", ".join(differ) if differ else \
        f"as pinned in {CONSTRAINTS_FILE.name}"


def _invoke(group: click.Group, args: list[str]) -> None:
    group.main(args=args, prog_name=group.name or "rimr", standalone_mode=False)


def _rimr(args: list[str]) -> None:
    """Run `rimr ARGS` (the group this command runs in) with --overwrite: the ledger decided that the
    step runs, so whatever a lost ledger left in its folder goes."""
    _invoke(click.get_current_context().find_root().command, args + ["--overwrite"])


@click.command("reproduce")
@click.argument("experiment", type=click.Choice(EXPERIMENTS))
@click.option("--scale", type=click.Choice(SCALES), default="smoke", show_default=True,
              help="smoke: minutes (CI); small: about 40 min on a 2-core CPU; medium: at most 3 h on a 2-core "
                   "CPU (docs/results/cars-medium); paper: the paper's sizes (GPU).")
@click.option("--out", required=True, type=click.Path(path_type=Path), help="Folder for data, runs and report.md.")
@click.option("--meshes", default=None,
              help="Mesh folder [default: the plan's, e.g. assets/cars, or the procedural cars it makes].")
@click.option("--unseen", default=None,
              help="Folder of meshes never trained on, evaluated beside the test split [default: the plan's].")
@click.option("--workers", type=POSITIVE_INT, default=2, show_default=True, help="Generation worker processes.")
@click.option("--seed", type=NON_NEGATIVE_INT, default=0, show_default=True)
@click.option("--device", type=click.Choice(["auto", "cpu", "cuda"]), default="auto", show_default=True)
@click.option("--data-only", is_flag=True, help="Stop after the datasets (meshes, generate, generate-unseen).")
def reproduce_command(experiment, scale, out, meshes, unseen, workers, seed, device, data_only) -> None:
    """Generate the dataset, train Stage 1, predict depth, train the Stage-2 variants, evaluate, report."""

    plan = load_plan(experiment, scale)
    unknown = sorted(set(plan.variants) - set(VARIANTS))
    if unknown:
        raise RimrError(f"reproduction plan {experiment}-{scale}: variants {unknown} unknown; known: "
                        f"{', '.join(sorted(VARIANTS))}")
    if meshes:
        mesh_dir = Path(meshes).resolve()
        if not mesh_dir.exists():
            raise RimrError(f"{mesh_dir}: mesh folder not found")
    elif not plan.procedural_cars:
        mesh_dir = _resolve_meshes(plan.meshes)
    else:
        mesh_dir = None  # the meshes step makes them
    unseen_dir, unseen_note = _unseen_folder(unseen, plan.unseen_meshes)
    out = out.resolve()
    # every given mesh is checked here, before the first file is written (procedural cars: once made)
    generate = None if mesh_dir is None else _generate(plan, mesh_dir, out / "data", seed, workers)
    generate_unseen = None if unseen_dir is None else _generate(plan, unseen_dir, out / "unseen", seed, workers,
                                                                unseen=True)
    libraries = library_versions(TRAINING_LIBRARIES + SHARD_LIBRARIES + BACKEND_LIBRARIES["embree"])
    pinning = _pinning(libraries)
    click.echo(f"rimr reproduce: library versions {pinning}", err=True)
    if unseen_note:
        click.echo(f"rimr reproduce: {unseen_note}", err=True)
    created = not out.exists()
    out.mkdir(parents=True, exist_ok=True)
    try:
        _reproduce(plan, out, experiment, scale, meshes, generate, generate_unseen, unseen_note, workers, seed,
                   device, libraries, pinning, data_only)
    except BaseException:
        if created and {p.name for p in out.iterdir()} <= {STATE_FILE}:  # no step left anything to resume
            shutil.rmtree(out)
        raise


def _generate(plan: ReproducePlan, meshes: Path, dest: Path, seed: int, workers: int, unseen: bool = False):
    """(the checked GenerateConfig, the `rimr-sim generate` arguments) of the plan's dataset of
    `meshes`, or with `unseen` of its unseen meshes (all samples in one split, for evaluation only)."""
    from rimr.dataset.generate import build_config
    orientations = plan.unseen_orientations if unseen else plan.orientations
    split, fraction = (None, 0.0) if unseen else (plan.split, plan.test_fraction)
    # the unseen meshes keep an even grid of yaws (axis-aligned and diagonal aspects alike)
    yaws = DEFAULT_YAWS if unseen else plan.yaws
    # every mesh is loaded and checked here, before the first file is written
    config = build_config([meshes], orientations=orientations, rig=plan.rig, scenario=plan.scenario, seed=seed,
                          quality=plan.quality, split=split, test_fraction=fraction, yaws=yaws)
    args = ["generate", "--meshes", str(meshes), "--out", str(dest), "--orientations", str(orientations),
            "--quality", plan.quality, "--rig", plan.rig, "--scenario", plan.scenario, "--seed", str(seed),
            "--workers", str(workers)]
    args += ["--split", split] if split else ["--test-fraction", "0" if unseen else str(fraction)]
    if yaws != DEFAULT_YAWS:  # the default: the other plans' arguments (and step hashes) stay as they were
        args += ["--yaws", yaws]
    return config, args


def stage1_inference_args(plan: ReproducePlan) -> list[str]:
    """The options of the plan's Stage-1 predict and evaluate steps (a key the plan leaves out adds none,
    so other plans' step arguments stay as they were)."""
    args = []
    if plan.stage1.flying_pixel_jump_m is not None:
        args += ["--flying-pixel-jump-m", str(plan.stage1.flying_pixel_jump_m)]
    if plan.stage1.test_time_mirror is not None:
        args.append("--test-time-mirror" if plan.stage1.test_time_mirror else "--no-test-time-mirror")
    if plan.stage1.test_time_range_shift is not None:
        args += ["--test-time-range-shift", str(plan.stage1.test_time_range_shift)]
    return args


def _unseen_folder(option: str | None, planned: str) -> tuple[Path | None, str]:
    """(folder of the unseen meshes or None, a note when the rows are skipped)."""
    if option:
        path = Path(option).resolve()
        if not path.is_dir():
            raise RimrError(f"{path}: --unseen folder not found")
        return path, ""
    if not planned:
        return None, ""
    for base in (Path.cwd(), REPO_ROOT):
        if (base / planned).is_dir():
            return (base / planned).resolve(), ""
    return None, (f"unseen meshes {planned} not found (looked in {Path.cwd()} and {REPO_ROOT}): the unseen rows "
                  "are skipped; pass --unseen FOLDER")


def _reproduce(plan: ReproducePlan, out: Path, experiment: str, scale: str, meshes, generate, generate_unseen,
               unseen_note: str, workers: int, seed: int, device: str, libraries: dict, pinning: str,
               data_only: bool = False) -> None:
    """The steps of `rimr reproduce` into the folder `out` (see the module docstring). `generate` and
    `generate_unseen`: `_generate`'s (config, arguments) of the dataset (None: the procedural cars of
    the `meshes` step) and of the unseen meshes (None: there are none)."""
    steps = Steps(out)
    command = shlex.join(["rimr", "reproduce", experiment, "--scale", scale, "--out", str(out)]
                         + (["--meshes", meshes] if meshes else []) + ["--seed", str(seed)])
    data, stage1, pred1 = out / "data", out / "stage1", out / "pred1"

    upstream_data = []
    if generate is None:
        mesh_dir = out / "meshes"
        cars = ["assets", "cars", "--count", str(plan.procedural_cars), "--seed", str(plan.mesh_seed),
                "--out", str(mesh_dir), "--overwrite"]
        steps.run("meshes", cars, [], [mesh_dir / "meshes.toml"], lambda resume: _invoke(sim_cli, cars))
        upstream_data = ["meshes"]
        generate = _generate(plan, mesh_dir, data, seed, workers)
    gen_config, gen = generate
    steps.run("generate", gen, upstream_data, [data / "manifest.json"], lambda resume: _invoke(sim_cli, gen),
              inputs=gen_config.config_hash)
    unseen = out / "unseen"
    if generate_unseen is not None:
        ucfg, ugen = generate_unseen
        steps.run("generate-unseen", ugen, [], [unseen / "manifest.json"], lambda resume: _invoke(sim_cli, ugen),
                  inputs=ucfg.config_hash)
    if data_only:
        click.echo(f"rimr reproduce: datasets are in {out} (--data-only: stopping before training)")
        return

    def overrides(stage: str) -> list[str]:
        return list(plan.stage(stage).set) + ([f"train.device={device}"] if device != "auto" else [])

    def train_args(stage: str, data_dir: Path, run: Path, extra: list[str]) -> list[str]:
        args = ["train", stage, "--data", str(data_dir), "--out", str(run), "--config", plan.stage(stage).config]
        if plan.stage(stage).steps:
            args += ["--max-steps", str(plan.stage(stage).steps)]
        for kv in overrides(stage):
            args += ["--set", kv]
        if plan.train_split != "train":  # "train" is the command's default: the args (and hashes) stay as they were
            args += ["--split", plan.train_split]
        return args + extra

    def trainer(args: list[str], run: Path) -> Callable[[bool], None]:
        def action(resume: bool) -> None:
            # --resume continues the checkpoint, or starts afresh when the step died before one
            root = click.get_current_context().find_root().command
            _invoke(root, args + (["--resume"] if resume else ["--overwrite"]))
        return action

    def resolved(stage: str) -> dict:
        """The training config the preset name and overrides stand for (so an edited preset retrains),
        as its values that differ from the defaults (so a new option at its default does not)."""
        return load_config(plan.stage(stage).config, overrides(stage), stage=stage).non_default()

    t1 = train_args("stage1", data, stage1, [])
    steps.run("train-stage1", t1, ["generate"], [stage1], trainer(t1, stage1),
              inputs=resolved("stage1"))
    stage1_opts = stage1_inference_args(plan)
    p1 = ["predict", "stage1", "--checkpoint", str(stage1 / "checkpoint.pt"), "--data", str(data), "--out", str(pred1),
          "--device", device, *stage1_opts]
    steps.run("predict-stage1", p1, ["train-stage1"], [pred1 / "manifest.json"], lambda r: _rimr(p1))
    e1 = ["evaluate", "stage1", "--checkpoint", str(stage1 / "checkpoint.pt"), "--data", str(data), "--split", "test",
          "--out", str(out / "eval1"), "--device", device, *stage1_opts]
    if plan.eval_max_views:
        e1 += ["--max-items", str(plan.eval_max_views)]
    steps.run("evaluate-stage1", e1, ["train-stage1"], [out / "eval1" / "metrics.json"], lambda r: _rimr(e1))

    runs = []
    for variant in plan.variants:
        run = out / f"stage2-{variant}"
        t2 = train_args("stage2", pred1, run, ["--variant", variant])
        steps.run(f"train-stage2-{variant}", t2, ["predict-stage1"], [run], trainer(t2, run),
                  inputs=resolved("stage2"))
        runs.append(run)
    checkpoints2 = [a for r in runs for a in ("--checkpoint", str(r / "checkpoint.pt"))]
    e2 = ["evaluate", "stage2", *checkpoints2, "--data", str(pred1), "--split", "test", "--out", str(out / "eval2"), "--device", device]
    steps.run("evaluate-stage2", e2, [f"train-stage2-{v}" for v in plan.variants] + ["predict-stage1"],
              [out / "eval2" / "metrics.json"], lambda r: _rimr(e2))

    has_unseen = generate_unseen is not None and (unseen / "manifest.json").exists()
    if has_unseen:
        ue1 = ["evaluate", "stage1", "--checkpoint", str(stage1 / "checkpoint.pt"), "--data", str(unseen), "--split",
               "all", "--out", str(out / "eval1-unseen"), "--device", device, *stage1_opts]
        steps.run("evaluate-stage1-unseen", ue1, ["train-stage1", "generate-unseen"],
                  [out / "eval1-unseen" / "metrics.json"], lambda r: _rimr(ue1))
        up1 = ["predict", "stage1", "--checkpoint", str(stage1 / "checkpoint.pt"), "--data", str(unseen), "--out",
               str(out / "pred1-unseen"), "--device", device, *stage1_opts]
        steps.run("predict-stage1-unseen", up1, ["train-stage1", "generate-unseen"],
                  [out / "pred1-unseen" / "manifest.json"], lambda r: _rimr(up1))
        ue2 = ["evaluate", "stage2", *checkpoints2, "--data", str(out / "pred1-unseen"), "--split", "all", "--out", str(out / "eval2-unseen"),
               "--device", device]
        steps.run("evaluate-stage2-unseen", ue2, [f"train-stage2-{v}" for v in plan.variants]
                  + ["predict-stage1-unseen"], [out / "eval2-unseen" / "metrics.json"], lambda r: _rimr(ue2))

    eval2 = load_json(out / "eval2" / "metrics.json")
    best = min(plan.variants, key=lambda v: eval2.get(v, {}).get("chamfer_m", {}).get("mean", float("inf")))
    clouds = out / "clouds"
    p2 = ["predict", "stage2", "--checkpoint", str(out / f"stage2-{best}" / "checkpoint.pt"), "--data", str(pred1),
          "--split", "test", "--out", str(clouds), "--with-input", "--figures", "2", "--device", device]
    steps.run("predict-stage2", p2, ["evaluate-stage2"], [clouds], lambda r: _rimr(p2))
    fig1 = out / "figures" / "stage1.png"
    steps.run("figures", [str(fig1)], ["predict-stage1"], [fig1], lambda r: stage1_figure(data, pred1, fig1))
    figures = {"Stage 1: radar input | Stage-1 output | ground truth": [fig1] if fig1.exists() else [],
               f"Stage 2 ({best}): input | output | ground truth": sorted(clouds.glob("*.png"))}
    if plan.train_split == "fit":
        curves = out / "figures" / "learning-curves.png"
        runs_of = {"Stage 1": stage1, **{f"Stage 2 {v}": out / f"stage2-{v}" for v in plan.variants}}
        if learning_curves_figure(runs_of, curves) is not None:  # None: no run reached an epoch's end
            figures["Learning curves (fit vs val, every epoch)"] = [curves]
    sides = out / "figures" / "side-by-side.png"
    steps.run("side-by-side", [str(sides), best], ["evaluate-stage2"] + (["predict-stage1-unseen"] if has_unseen else []),
              [sides], lambda r: side_by_side_figure(out, best, sides, unseen=has_unseen))
    which = "three test, one unseen" if has_unseen else "test"
    figures[f"Four samples ({which}): radar | Stage 1 | truth, and coarse | Stage 2 ({best}) | truth"] = \
        [sides.with_name(sides.stem + "-stage1.png"), sides]
    for name in ("eval1", "eval2", "eval1-unseen", "eval2-unseen"):
        figures.update({f"{name}: {p.stem}": [p] for p in sorted((out / name).glob("*.png"))})

    unseen_metrics = None
    if has_unseen:
        unseen_metrics = (load_json(out / "eval1-unseen" / "metrics.json"),
                          load_json(out / "eval2-unseen" / "metrics.json"))
    notes = [unseen_note] if unseen_note else []
    if plan.train_split == "fit":
        notes.append("Both stages trained on the fit split: the training samples less the val split (one eighth "
                     "of them, `dataset/shards.py` VAL_FRACTION), on which the learning curves are measured.")
    notes.append("The test split shares its meshes with training and differs in orientation (as the paper "
                 "splits)" + ("; the unseen rows are meshes no training set holds." if has_unseen else "."))
    report = write_report(out, experiment=experiment, scale=scale, command=command,
                          revision=code_revision(mark_changes=True), steps=steps.this_run,
                          libraries=libraries, pinning=pinning,
                          eval1=load_json(out / "eval1" / "metrics.json"), eval2=eval2, figures=figures,
                          machine=_machine(), unseen=unseen_metrics, notes=notes)
    click.echo(f"rimr reproduce: wrote {report}")
