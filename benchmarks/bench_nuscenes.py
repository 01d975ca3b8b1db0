"""Conversion speed (scenes/s) and size on disk per scene of ``convert-nuscenes`` (issue 7's report).

Builds the test fixture in the official nuScenes on-disk layout (``tests/nuscenes_fixture.py``) scaled to
``--keyframes`` annotated samples per scene (41 keyframes = 241 CAM_FRONT frames = 20 s at 12 Hz), then
converts it with ``roxdrive.scenes.nuscenes.convert``.

    python benchmarks/bench_nuscenes.py --keyframes 41 --crowd 60 --workers 0
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from nuscenes_fixture import build_nuscenes  # noqa: E402

from roxdrive.scenes import read_scene  # noqa: E402
from roxdrive.scenes.nuscenes import convert  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--keyframes", type=int, default=41, help="annotated samples per scene (default 41)")
    parser.add_argument("--crowd", type=int, default=60, help="extra agent tracks per scene (default 60)")
    parser.add_argument("--workers", type=int, default=0, help="converter worker processes (default 0)")
    parser.add_argument("--repeats", type=int, default=3, help="timed conversions, fresh output each (default 3)")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "nuscenes"
        build_nuscenes(root, keyframes=args.keyframes, crowd=args.crowd)
        times, names, out = [], [], None
        for r in range(args.repeats):
            out = Path(tmp) / f"out{r}"
            start = time.perf_counter()
            names = convert(root, version="v1.0-mini", out=out, workers=args.workers, progress=False)
            times.append(time.perf_counter() - start)
        files = sorted((out / "scenes").glob("*.npz"))
        sizes = np.array([f.stat().st_size for f in files]) / 1e6
        frames = [len(read_scene(f).timestamps) for f in files]
        agents = [len(read_scene(f).agent_category) for f in files]
    best = min(times)
    print(f"{len(names)} scenes, {np.mean(frames):.0f} CAM_FRONT frames and {np.mean(agents):.0f} agents per scene")
    print(f"conversion (--workers {args.workers}): {len(names) / best:.1f} scenes/s "
          f"({1e3 * best / len(names):.0f} ms/scene, best of {args.repeats})")
    print(f"size on disk: {sizes.mean():.2f} MB/scene (min {sizes.min():.2f}, max {sizes.max():.2f})")


if __name__ == "__main__":
    main()
