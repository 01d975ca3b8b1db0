"""DataLoader throughput of the shared DrivingDataModule for each task at the default config.

    python benchmarks/bench_dataloader.py [--root data/synthetic] [--batches 20] [--num-workers 2 0] [--threads 1]

Generates the embedded synthetic dataset into ``--root`` if it is empty, then, for each task and each
``--num-workers`` value, times ``--batches`` shuffled training batches after one warm-up batch (worker
start-up excluded; scene caches and renderers fill as training would fill them). Every other
DrivingDataModule argument keeps its default (batch 16, 64 x 128 front frames, 12 Hz)."""

from __future__ import annotations

import argparse
import time

import torch
from roxdrive.datamodules import DrivingDataModule


def bench(task: str, root: str, batches: int, num_workers: int, seed: int = 0) -> tuple[float, int]:
    """Samples/s over ``batches`` training batches of ``task`` after one warm-up batch, and the batch size."""
    torch.manual_seed(seed)  # the shuffle order
    dm = DrivingDataModule(source="synthetic", root=root, task=task, num_workers=num_workers)
    dm.prepare_data()
    dm.setup("fit")
    loader = iter(dm.train_dataloader())
    next(loader)
    start, samples = time.perf_counter(), 0
    for _ in range(batches):
        samples += len(next(loader))
    return samples / (time.perf_counter() - start), dm.batch_size


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--root", default="data/synthetic")
    parser.add_argument("--batches", type=int, default=20)
    parser.add_argument("--num-workers", type=int, nargs="+", default=[2, 0])
    parser.add_argument("--tasks", nargs="+", default=["imitation", "inverse_dynamics", "closed_loop"])
    parser.add_argument("--threads", type=int, default=None, help="torch threads of the main process, which "
                        "renders when --num-workers is 0 (default: torch's; workers always use 1)")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    for workers in args.num_workers:
        for task in args.tasks:
            rate, batch = bench(task, args.root, args.batches, workers)
            print(f"{task:>17}: {rate:8.1f} samples/s  (batch {batch}, {workers} workers, {args.batches} batches, "
                  f"main process {torch.get_num_threads()} threads)", flush=True)


if __name__ == "__main__":
    main()
