"""A generation job in its own process, for the kill and concurrency tests: plan over the whole
simulated dataset, then every shard of the asked range, through the library (no Prefect).

    python gen_worker.py SIM_ROOT TABLES_ROOT FIRST:LAST SHARD_SIZE
"""

import sys

from neucov.config import build_config
from neucov.datasets import KittiOdometryReader
from neucov.generation import job as generate

CFG = {
    "local_map": {"n_prev": 4, "n_next": 2, "scan_voxel_m": 0.5, "edge_policy": "partial"},
    "perturbation": {"n_trials": 8},
    "icp": {"max_iterations": 20},
    "split": {"n_train": 12, "n_val": 4, "n_test": 6},
    "generation": {"task_runner": "sequential"},
}


def roots(tables_root: str) -> dict[str, str]:
    sep = "" if tables_root.endswith("/") else "/"
    return {name: f"{tables_root}{sep}{name}" for name in generate.TABLES}


def config(shard_size: int):
    return build_config({**CFG, "generation": {**CFG["generation"], "shard_size": shard_size}})


def main(sim_root: str, tables_root: str, frames: str, shard_size: int) -> None:
    cfg = config(shard_size)
    reader = KittiOdometryReader(sim_root, "00")
    lo, hi = (int(x) for x in frames.split(":"))
    shards, _ = generate.plan({"00": reader}, cfg, ["00"], {"00": (lo, hi)})
    for shard in shards:
        generate.process_shard(reader, shard, cfg, roots(tables_root))


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2], sys.argv[3], int(sys.argv[4]))
