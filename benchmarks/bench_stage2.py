"""Stage-2 benchmark: training step time against the bare networks on the same batch; Chamfer cost.

    python benchmarks/bench_stage2.py [--config cpu|paper] [--repeats 5] [--threads 1]

Per variant, three timings of one optimisation step on the same batch:
  trainer  - `Trainer.train_step` (task, losses, both Adam steps, AMP/DDP plumbing)
  direct   - the same losses and Adam steps written out by hand (no trainer)
  bare     - the networks alone: forward, backward of sum(output) (and D on real and fake), Adam steps
so trainer / direct is the trainer's overhead and direct / bare the cost of Chamfer + soft IoU.
Chamfer: our chunked pure-torch Chamfer (forward + backward) for 2k and 16k points per cloud, against
one full torch.cdist matrix (forward only; its memory is 4 N^2 bytes).
"""
from __future__ import annotations

import argparse
import statistics
import time

import torch

from rimr.models.cloud_losses import chamfer_distance, soft_voxel_iou
from torch.utils.data import TensorDataset

from rimr.models.stage2_networks import VARIANTS, get_variant
from rimr.models.stage2_task import Stage2Task, discriminator_terms, generator_terms
from rimr.models.stages import load_config
from rimr.models.trainer import Trainer


def timed(fn, repeats: int) -> float:
    fn()  # warm-up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def step_timings(config_name: str, variant: str, repeats: int, tmp: str) -> dict[str, float]:
    cfg = load_config(config_name, [f"task.variant={variant}", "train.device=cpu", "train.num_workers=0"],
                      stage="stage2")
    bsz = cfg.optim.batch_size
    # random clouds of car size: the step's cost does not depend on what the points show
    g = torch.Generator().manual_seed(0)
    batch = {"coarse": 2.0 * torch.rand(bsz, cfg.task.n_points, 3, generator=g) - 1.0,
             "gt": 2.0 * torch.rand(bsz, cfg.task.gt_points or 2048, 3, generator=g) - 1.0}
    data = TensorDataset(batch["coarse"], batch["gt"])  # the trainer only counts its items here
    trainer = Trainer(cfg, data, tmp, Stage2Task)
    out = {"trainer": timed(lambda: trainer.train_step(batch), repeats)}
    G, D = trainer.bare["G"], trainer.bare.get("D")
    opt = trainer.optimizers
    v = get_variant(variant)

    def direct():
        res = G(batch["coarse"])
        if D is not None:
            opt["D"].zero_grad()
            sum(discriminator_terms(D, batch["coarse"], batch["gt"], res["points"]).values()).backward()
            opt["D"].step()
            D.requires_grad_(False)
        opt["G"].zero_grad()
        sum(generator_terms(res, batch["coarse"], batch["gt"], cfg.task, v, D).values()).backward()
        opt["G"].step()
        if D is not None:
            D.requires_grad_(True)

    def bare():
        res = G(batch["coarse"])["points"]
        if D is not None:
            opt["D"].zero_grad()
            (D(batch["coarse"], batch["gt"]).sum() + D(batch["coarse"], res.detach()).sum()).backward()
            opt["D"].step()
        opt["G"].zero_grad()
        (res.sum() + (D(batch["coarse"], res).sum() if D is not None else 0)).backward()
        opt["G"].step()

    out["direct"] = timed(direct, repeats)
    out["bare"] = timed(bare, repeats)
    return out


def chamfer_timings(repeats: int) -> list[tuple[int, float, float, float]]:
    rows = []
    g = torch.Generator().manual_seed(0)
    for n in (2048, 16384):
        a = torch.rand(1, n, 3, generator=g, requires_grad=True)
        b = torch.rand(1, n, 3, generator=g)

        def ours():
            a.grad = None
            chamfer_distance(a, b).sum().backward()

        def full():
            with torch.no_grad():
                d = torch.cdist(a, b)
                d.min(2)[0].mean() + d.min(1)[0].mean()

        def iou():
            soft_voxel_iou(a, b, 0.05)

        rows.append((n, timed(ours, repeats), timed(full, repeats), timed(iou, repeats)))
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="cpu")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--threads", type=int, default=torch.get_num_threads())
    ap.add_argument("--variants", default=",".join(VARIANTS))
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    import tempfile
    cfg = load_config(args.config, stage="stage2")
    print(f"torch {torch.__version__}, {args.threads} thread(s), config {args.config}: batch {cfg.optim.batch_size}, "
          f"n = {cfg.task.n_points}, m = {cfg.task.m_points}, gt = {cfg.task.gt_points}, median of {args.repeats}")
    print("| variant | trainer step (s) | direct (s) | bare networks (s) | trainer/direct | direct/bare |")
    print("|---|---|---|---|---|---|")
    for variant in args.variants.split(","):
        with tempfile.TemporaryDirectory() as tmp:
            t = step_timings(args.config, variant, args.repeats, tmp)
        print(f"| {variant} | {t['trainer']:.3f} | {t['direct']:.3f} | {t['bare']:.3f} | "
              f"{t['trainer'] / t['direct']:.2f} | {t['direct'] / t['bare']:.2f} |")
    print()
    print("| points per cloud | chunked Chamfer fwd+bwd (s) | full cdist fwd (s) | ratio | soft IoU fwd @5 cm (s) |")
    print("|---|---|---|---|---|")
    for n, ours, full, iou in chamfer_timings(args.repeats):
        print(f"| {n} | {ours:.4f} | {full:.4f} | {ours / full:.2f} | {iou:.4f} |")


if __name__ == "__main__":
    main()
