"""Stage-1 training step: the whole trainer step (data loading included) against the bare networks.

For each preset (cpu, paper) in its own process (so peak memory is that preset's alone):
- "trainer": the next batch from the trainer's DataLoader (`Stage1Dataset`, as in a real run: cubes
  made from the IF samples in the workers with task.cube_maker = "loader", or from a batch of IF
  samples on the training device with "device") plus `Trainer.train_step`, seconds per step;
- "bare": the same networks, losses and Adam steps written out by hand on one batch already in
  memory, seconds per step; the two alternate, so a changing load on a shared machine hits both;
and the ratio trainer / bare (target <= 1.2: the loader and the loop must not be the bottleneck),
plus the process's peak resident memory.

    python benchmarks/bench_stage1.py [--data DIR] [--steps 6] [--presets cpu,paper] [--threads 2]
                                      [--runs loader:1,device:0]

--runs lists the (task.cube_maker, loader workers) pairs to measure: by default the cpu preset's
(cube_maker = "device", no workers) and the earlier setting (numpy cubes in one worker).

Without --data a small dataset of random IF samples (the DSP cost does not depend on content) is
written to a temporary folder.
"""
from __future__ import annotations

import argparse
import functools
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def make_dataset(root: Path, n_samples: int = 16, n_views: int = 4) -> None:
    import numpy as np

    from rimr.dataset.shards import write_manifest, write_shard
    from rimr.simulator.radar.rig import load_rig

    rig = load_rig("3drimr-2snap")
    rng = np.random.default_rng(0)
    h, w = rig.camera.height, rig.camera.width
    shape = (n_samples, n_views, rig.num_antennas, rig.chirp.num_samples)
    depth = np.zeros((n_samples, n_views, h, w), np.float32)
    depth[..., h // 3: h // 2, w // 4: 3 * w // 4] = 5.0
    arrays = {"radar/if": ((rng.normal(size=shape) + 1j * rng.normal(size=shape)) * 1e-6).astype(np.complex64),
              "radar/antennas": rig.virtual_positions_m.astype(np.float32),
              "radar/tx": rig.tx_positions_m.astype(np.float32), "radar/rx": rig.rx_positions_m.astype(np.float32),
              "camera/depth": depth, "camera/intrinsics": rig.camera.intrinsics.astype(np.float32),
              "pose/sensor_to_world": np.tile(rig.views.poses().astype(np.float32), (n_samples, 1, 1, 1)),
              "object/box": np.zeros((n_samples, 7), np.float32)}
    root.mkdir(parents=True, exist_ok=True)
    digest = write_shard(root / "shard-00000.h5", arrays, {"rig": rig.to_json()})
    write_manifest(root, [{"file": "shard-00000.h5", "num_samples": n_samples, "sha256": digest}],
                   config_hash="bench", split=["train"] * n_samples)


def bare_step(trainer, cube, real) -> None:
    """The networks' forward + backward + Adam steps on one in-memory batch, no trainer, no loader."""
    import torch
    import torch.nn.functional as F

    task, G, D = trainer.task, trainer.bare["G"], trainer.bare["D"]
    optG, optD = trainer.optimizers["G"], trainer.optimizers["D"]
    cfg = task.cfg
    fake = G(cube)
    optD.zero_grad(set_to_none=True)
    n = real.shape[0]
    p = D(cube, torch.cat([real, fake.detach()]))
    pr, pf = p[:n], p[n:]
    (0.5 * (F.mse_loss(pr, torch.ones_like(pr)) + F.mse_loss(pf, torch.zeros_like(pf)))).backward()
    optD.step()
    D.requires_grad_(False)
    optG.zero_grad(set_to_none=True)
    p = D(cube, torch.cat([real, fake]))[n:]
    loss = cfg.gan_weight * F.mse_loss(p, torch.ones_like(p)) + cfg.l1_weight * F.l1_loss(fake, real)
    if task.perceptual.net is not None:
        loss = loss + cfg.perceptual_weight * task.perceptual(fake, real)
    loss.backward()
    optG.step()
    D.requires_grad_(True)


def run_one(preset: str, data: Path, steps: int, workers: int, maker: str) -> dict:
    """Trainer steps (next batch from the loader + train_step) and bare steps, alternating, so that
    a changing load on a shared machine hits both alike; medians."""
    import torch
    import torch.nn.functional as F

    from rimr.dataset.stage1 import Stage1Dataset
    from rimr.models.stage1_task import Stage1Task, data_info
    from rimr.models.stages import load_config
    from rimr.models.trainer import Trainer

    cfg = load_config(preset, ["train.device=cpu", f"train.num_workers={workers}", "train.image_every=0",
                               "train.log_every=1000", "train.checkpoint_every=100000",
                               f"task.cube_maker={maker}"], stage="stage1")
    ds = Stage1Dataset(data, split="train", return_if=maker == "device")
    with tempfile.TemporaryDirectory() as run:
        tr = Trainer(cfg, ds, run, functools.partial(Stage1Task, rig=ds.rig),
                     data_info=data_info(ds))
        batches = iter(tr._loader(0, 0))
        first = next(batches)
        tr.train_step(first)  # warm-up: allocations, worker start
        task = tr.task
        cube = task.prepare_cube(task.cube_of_batch(first, tr.device))
        real = (F.interpolate(first["depth"][:, None], size=task.out_size, mode="nearest-exact")
                / task.cfg.max_depth_m).clamp(0, 1)
        bare_step(tr, cube, real)
        t_trainer, t_bare, t_load = [], [], []
        for _ in range(min(steps, tr.steps_per_epoch - 2)):
            t0 = time.perf_counter()
            batch = next(batches)
            t1 = time.perf_counter()
            tr.train_step(batch)
            t2 = time.perf_counter()
            bare_step(tr, cube, real)
            t3 = time.perf_counter()
            t_trainer.append(t2 - t0)
            t_load.append(t1 - t0)
            t_bare.append(t3 - t2)
    med = lambda v: sorted(v)[len(v) // 2]  # noqa: E731
    return {"preset": preset, "cube_maker": maker, "batch": cfg.optim.batch_size, "threads": torch.get_num_threads(),
            "workers": workers,
            "trainer_s_per_step": med(t_trainer), "bare_s_per_step": med(t_bare),
            "ratio": med([a / b for a, b in zip(t_trainer, t_bare)]), "loader_wait_s": med(t_load),
            "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=None)
    ap.add_argument("--steps", type=int, default=6)
    ap.add_argument("--presets", default="cpu,paper")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--runs", default="loader:1,device:0", help="CUBE_MAKER:WORKERS pairs to measure")
    ap.add_argument("--workers", type=int, default=0, help=argparse.SUPPRESS)
    ap.add_argument("--cube-maker", default="device", help=argparse.SUPPRESS)
    ap.add_argument("--one", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.one:
        import torch
        torch.set_num_threads(args.threads)
        print(json.dumps(run_one(args.one, args.data, args.steps, args.workers, args.cube_maker)))
        return
    with tempfile.TemporaryDirectory() as tmp:
        data = args.data or Path(tmp) / "data"
        if args.data is None:
            make_dataset(data)
        rows = []
        for preset in args.presets.split(","):
            for maker, workers in (run.split(":") for run in args.runs.split(",")):
                env = dict(os.environ, OMP_NUM_THREADS=str(args.threads))
                out = subprocess.run([sys.executable, __file__, "--one", preset, "--data", str(data), "--steps",
                                      str(args.steps), "--threads", str(args.threads), "--workers",
                                      workers, "--cube-maker", maker],
                                     check=True, capture_output=True, text=True, env=env)
                rows.append(json.loads(out.stdout.strip().splitlines()[-1]))
    print("| preset | cube maker | batch | threads | loader workers | trainer step (s) | bare step (s) | "
          "ratio (median of pairs) | waiting for data (s) | peak RSS (MiB) |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['preset']} | {r['cube_maker']} | {r['batch']} | {r['threads']} | {r['workers']} | {r['trainer_s_per_step']:.3f} | "
              f"{r['bare_s_per_step']:.3f} | {r['ratio']:.2f} | {r['loader_wait_s']:.3f} | "
              f"{r['peak_rss_mib']:.0f} |")


if __name__ == "__main__":
    main()
