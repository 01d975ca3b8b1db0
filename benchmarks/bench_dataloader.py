"""DataLoader throughput of the shared DrivingDataModule for each task at the default config.

    python benchmarks/bench_dataloader.py [--root data/synthetic] [--batches 20] [--num-workers 2]

Generates the embedded synthetic dataset into ``--root`` if it is empty, then times ``--batches``
training batches per task after one warm-up batch (worker start-up and scene caches excluded)."""

from __future__ import annotations

import argparse
import time

from datamodules import DrivingDataModule


def bench(task: str, root: str, batches: int, num_workers: int) -> float:
    dm = DrivingDataModule(source="synthetic", root=root, task=task, num_workers=num_workers)
    dm.prepare_data()
    dm.setup("fit")
    loader = iter(dm.train_dataloader())
    next(loader)
    start, samples = time.perf_counter(), 0
    for _ in range(batches):
        samples += len(next(loader))
    return samples / (time.perf_counter() - start)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--root", default="data/synthetic")
    parser.add_argument("--batches", type=int, default=20)
    parser.add_argument("--num-workers", type=int, default=2)
    args = parser.parse_args()
    for task in ("imitation", "inverse_dynamics", "closed_loop"):
        rate = bench(task, args.root, args.batches, args.num_workers)
        print(f"{task:>17}: {rate:8.1f} samples/s  (batch 16, {args.num_workers} workers)")


if __name__ == "__main__":
    main()
