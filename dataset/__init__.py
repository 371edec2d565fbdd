"""rimr.dataset: the shard contract (docs/contract.md), dataset generation, radar DSP, torch datasets."""
