"""``python -m roxdrive.scenes {validate,index,synth,convert-nuscenes}``: scene dataset tools."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from roxdrive.errors import DEBUG_ENV, argparse_options, debug_requested, readable_errors
from roxdrive.scenes import SceneIndex, validate_dir, write_index


def _validate(args: argparse.Namespace) -> int:
    problems = validate_dir(args.dir)
    for p in problems:
        print(p)
    n_files = len(list(Path(args.dir).rglob("*.npz")))
    bad = len({p.file for p in problems})
    print(f"{n_files} scene files, {bad} with problems, {len(problems)} problems in all")
    return 1 if problems else 0


def _index(args: argparse.Namespace) -> int:
    path = write_index(args.dir)
    print(f"wrote {path} ({len(SceneIndex(args.dir))} scenes)")
    return 0


def _synth(args: argparse.Namespace) -> int:
    from roxdrive.scenes.synthetic import generate_dataset, summarize

    generate_dataset(args.out, num_scenes=args.scenes, seed=args.seed, duration_s=args.duration)
    print(summarize(args.out))
    return 0


def _convert_nuscenes(args: argparse.Namespace) -> int:
    from roxdrive.scenes.nuscenes import convert

    convert(args.dataroot, version=args.version, out=args.out, workers=args.workers,
            map_radius_m=args.map_radius, command_threshold_m=args.command_threshold)
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m roxdrive.scenes", description=__doc__)
    parser.add_argument("--debug", action="store_true", help=f"show the traceback of an error (or {DEBUG_ENV}=1)")
    sub = parser.add_subparsers(dest="cmd", required=True)
    p = sub.add_parser("validate", help="check every scene file of a dataset folder; exit 1 on any problem")
    p.add_argument("dir")
    p.set_defaults(fn=_validate)
    p = sub.add_parser("index", help="(re)build a dataset folder's index.json")
    p.add_argument("dir")
    p.set_defaults(fn=_index)
    p = sub.add_parser("synth", help="generate the embedded synthetic driving dataset")
    p.add_argument("--out", required=True)
    p.add_argument("--scenes", type=int, default=64)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--duration", type=float, default=20.0, help="seconds per scene (>= 20)")
    p.set_defaults(fn=_synth)
    p = sub.add_parser("convert-nuscenes", help="convert the official nuScenes layout into canonical scenes")
    p.add_argument("--dataroot", required=True)
    p.add_argument("--version", default="v1.0-trainval", choices=["v1.0-trainval", "v1.0-mini"])
    p.add_argument("--out", required=True)
    p.add_argument("--workers", type=int, default=4)
    p.add_argument("--map-radius", type=float, default=80.0, help="metres of map kept around the ego path")
    p.add_argument("--command-threshold", type=float, default=2.0,
                   help="lateral offset (m) 3 s ahead beyond which the driving command is left/right")
    p.set_defaults(fn=_convert_nuscenes)
    debug, argv = debug_requested(list(sys.argv[1:] if argv is None else argv))
    args = parser.parse_args(argv)
    with readable_errors(debug, argparse_options(args, positional=("dir",))):  # SceneError, NuScenesError, ...
        return args.fn(args)


if __name__ == "__main__":
    sys.exit(main())
