"""VLAPlanner forward time per session-step and peak memory, on the tiny random-weight test models.

    python benchmarks/bench_vla.py [--sessions 4] [--height 256 --width 512] [--repeats 10]

One decision step of a rollout is one ``VLAPlanner`` call on the observations of all live sessions (``S`` =
``--sessions``, 3 history frames of one camera each, frames of ``height x width``). Each family runs in its own
process (so its peak resident memory is its own) and reports, averaged over ``--repeats`` calls after one warm-up:
the input preparation (chat template, tokenizer, image processor), the backbone + heads forward without
gradients, and their sum divided by S; the peak resident memory of the process (``ru_maxrss``) after loading
and after the forward passes; and the prompt length in tokens.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
FAMILIES = ("qwen2_5_vl", "qwen3_vl", "gemma3")


def peak_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def measure(family: str, sessions: int, height: int, width: int, repeats: int) -> dict:
    sys.path.insert(0, str(REPO / "tests"))
    import torch
    from vla_models import build

    from roxdrive.batches import Observation
    from roxdrive.vla import VLAPlanner

    with tempfile.TemporaryDirectory() as tmp:
        path = build(family, Path(tmp) / family)
        torch.manual_seed(0)
        planner = VLAPlanner(str(path), num_anchors=3394, horizon=36, history_frames=3).eval()
    planner.set_vocabulary(torch.randn(3394, 36, 3))
    loaded = peak_mib()
    obs = Observation(frames=torch.rand(sessions, 3, 1, 3, height, width), speed=torch.full((sessions,), 6.0),
                      acceleration=torch.zeros(sessions), command=torch.ones(sessions, dtype=torch.long),
                      scene_id=[str(i) for i in range(sessions)])
    prepare = forward = 0.0
    with torch.no_grad():
        planner(obs)  # warm-up
        for _ in range(repeats):
            start = time.perf_counter()
            inputs = planner.encode_inputs(obs)
            middle = time.perf_counter()
            planner.heads(planner.features(inputs))
            forward += time.perf_counter() - middle
            prepare += middle - start
    prepare, forward = prepare / repeats, forward / repeats
    return {"family": family, "sessions": sessions, "frames": f"3 x {height} x {width}",
            "prompt_tokens": int(inputs["input_ids"].shape[1]),
            "backbone_parameters": sum(p.numel() for p in planner.backbone.parameters()),
            "prepare_ms": 1e3 * prepare, "forward_ms": 1e3 * forward,
            "ms_per_session_step": 1e3 * (prepare + forward) / sessions,
            "peak_rss_loaded_mib": loaded, "peak_rss_mib": peak_mib()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sessions", type=int, default=4)
    parser.add_argument("--height", type=int, default=256)
    parser.add_argument("--width", type=int, default=512)
    parser.add_argument("--repeats", type=int, default=10)
    parser.add_argument("--family", choices=FAMILIES, help="measure one family in this process (internal)")
    args = parser.parse_args()
    if args.family:
        print(json.dumps(measure(args.family, args.sessions, args.height, args.width, args.repeats)))
        return
    rows = []
    for family in FAMILIES:
        out = subprocess.run([sys.executable, __file__, "--family", family, "--sessions", str(args.sessions),
                              "--height", str(args.height), "--width", str(args.width), "--repeats",
                              str(args.repeats)], capture_output=True, text=True, check=True)
        rows.append(json.loads(out.stdout.strip().splitlines()[-1]))
    keys = list(rows[0])
    print("| " + " | ".join(keys) + " |\n|" + "---|" * len(keys))
    for row in rows:
        print("| " + " | ".join(f"{v:.1f}" if isinstance(v, float) else str(v) for v in row.values()) + " |")


if __name__ == "__main__":
    main()
