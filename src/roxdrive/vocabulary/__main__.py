"""The command line ``python -m roxdrive.vocabulary build --data <config> --k K --out <file.npz>``.

``--data`` is a stage YAML (its ``data:`` block builds the DataModule), a YAML holding only a DataModule's
``init_args`` (or a ``class_path``/``init_args`` pair), or a dataset folder in the canonical scene format (read
as ``source: scenes``); without a ``class_path`` the DataModule is ``roxdrive.datamodules.DrivingDataModule``.
Nothing imports this module but ``python -m``: it is the command-line layer, the one place in the package that
imports the DataModule.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

import yaml

from roxdrive.batches import build_datamodule
from roxdrive.datamodules import DrivingDataModule
from roxdrive.errors import DEBUG_ENV, argparse_options, debug_requested, readable_errors
from roxdrive.vocabulary import build_from_datamodule


def datamodule_from(data: str | os.PathLike):
    """A DataModule (task ``imitation``) from a stage YAML, a DataModule YAML, or a dataset folder."""
    data = Path(data)
    if data.is_dir():
        return DrivingDataModule(source="scenes", root=str(data), task="imitation")
    if not data.is_file():
        raise ValueError(f"--data {data}: neither a YAML file nor a dataset folder")
    config = yaml.safe_load(data.read_text()) or {}
    block = config.get("data", config)
    block = block if isinstance(block, dict) else {}
    init_args = dict(block.get("init_args", block))
    init_args["task"] = "imitation"
    init_args.pop("class_path", None)
    if "class_path" not in block:
        return DrivingDataModule(**init_args)
    return build_datamodule(block["class_path"], **init_args)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m roxdrive.vocabulary", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--debug", action="store_true", help=f"show the traceback of an error (or {DEBUG_ENV}=1)")
    sub = parser.add_subparsers(dest="command", required=True)
    build = sub.add_parser("build", help="cluster the training split's expert futures into K anchors")
    build.add_argument("--data", required=True, help="stage YAML, DataModule YAML, or dataset folder")
    build.add_argument("--k", type=int, required=True, help="number of anchors K")
    build.add_argument("--out", required=True, help="output .npz file")
    build.add_argument("--seed", type=int, default=0, help="k-means seed (default 0)")
    build.add_argument("--n-init", type=int, default=4, help="k-means restarts (default 4)")
    debug, argv = debug_requested(list(sys.argv[1:] if argv is None else argv))
    args = parser.parse_args(argv)
    with readable_errors(debug, argparse_options(args)):
        vocab = build_from_datamodule(datamodule_from(args.data), k=args.k, out=args.out, seed=args.seed,
                                      n_init=args.n_init)
    print(f"wrote {args.out}: K={vocab.k} anchors of {vocab.horizon_frames} points at {vocab.frame_rate} Hz "
          f"from {vocab.source} (seed {vocab.seed})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
