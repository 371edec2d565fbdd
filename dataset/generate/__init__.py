"""Dataset generation: `rimr-sim generate` as a library.

    config = build_config(["assets/cars"], orientations=4, quality="draft")   # checks every input
    plan = plan_run(config, "data/cars")                                       # what is still to do
    run_plan(plan, workers=2)                                                  # writes the shards

Modules: `config` (GenerateConfig: everything the bytes depend on, its hash, sample seeds), `plan`
(which shards a part makes, resume), `run` (writing shards and the manifest), `workers` (the process
pool), `sample` (one sample: scene, per-view trace, IF, depth, ground truth), `merge` (joining the
parts of a split run). Every sample's seed is a hash of (sample hash, global index), the sample hash
being the config hash without what only groups, labels or adds to samples (shard size, split, cached
cubes, SAR reference), and every random draw inside a sample comes from that seed. So a sample
depends on what changes it only: not on the worker count, the shard split, the shard size or what
ran before (docs/contract.md).
"""
from .config import GenerateConfig, build_config
from .merge import merge_datasets
from .plan import Plan, older_shards, plan_run
from .run import run_plan

__all__ = ["GenerateConfig", "Plan", "build_config", "merge_datasets", "older_shards", "plan_run", "run_plan"]
