"""benchmarks/ablations.py: the claim verdicts and pairings on hand numbers, the oracle filter, the run configs and
their identities, and the driver end to end on a tiny world (2 rows, 2 updates, 8 episodes)."""

import argparse
import importlib.util
import json
import math
import subprocess
import sys
from pathlib import Path

import pytest
import torch
import yaml
from closed_loop_scenes import TINY_CAMERA, straight_scene
from grpo_world import CHUNK, STEPS, N, make_world
from roxdrive.callbacks import OracleFilter

from roxdrive.evaluation import PlannerOutcomes, paired_flips
from roxdrive.scenes import write_index, write_scene

REPO = Path(__file__).resolve().parents[1]
spec = importlib.util.spec_from_file_location("ablations", REPO / "benchmarks/ablations.py")
ablations = importlib.util.module_from_spec(spec)
sys.modules["ablations"] = ablations  # dataclasses look their module up
spec.loader.exec_module(ablations)


def outcomes(failed: str, counted: str | None = None) -> PlannerOutcomes:
    bits = lambda text: torch.tensor([c == "1" for c in text])  # noqa: E731
    return PlannerOutcomes({}, bits(counted or "1" * len(failed)), bits(failed),
                           tuple(f"scene {i // 2}" for i in range(len(failed))))


def test_paired_flips_count_only_episodes_both_drove():
    # episodes: ref failed / other safe at 0 and 2 (2 is not counted for other), the reverse at 3
    ref, other = outcomes("10101"), outcomes("00011", counted="11011")
    flips = paired_flips(ref, other)
    assert (flips["closed_loop/fewer_failures"], flips["closed_loop/more_failures"]) == (1, 1)
    assert flips["closed_loop/sign_test_p"] == 1.0
    with pytest.raises(ValueError, match="same episodes"):
        paired_flips(ref, outcomes("1"))


def test_claim_verdict_needs_every_seed_significant_in_one_direction():
    # 10 / 0: p = 2 / 2^10 = 0.00195; 6 / 1: p = 2 * 8 / 128 = 0.125
    assert math.isclose(2 / 2**10, ablations.sign_test_pvalue(10, 0))
    # (episodes fewer, more, scenes fewer, more): 6 / 0 scenes has p = 2 / 64 = 0.031, 5 / 0 p = 0.0625
    assert ablations.claim_verdict([(10, 0, 6, 0), (12, 1, 7, 0), (9, 0, 6, 0)]) == "reproduced"
    assert ablations.claim_verdict([(0, 10, 0, 6), (1, 12, 0, 7), (0, 9, 0, 6)]) == "not reproduced"
    assert ablations.claim_verdict([(10, 0, 6, 0), (6, 1, 6, 0), (9, 0, 6, 0)]) == "inconclusive (p >= 0.05)"
    assert ablations.claim_verdict([(10, 0, 6, 0), (0, 10, 0, 6), (9, 0, 6, 0)]) == "inconclusive (p >= 0.05)"
    # the episodes are significant in every seed, but one seed's gain sits in too few scenes: no claim
    assert ablations.claim_verdict([(10, 0, 6, 0), (12, 1, 5, 0), (9, 0, 6, 0)]) == "inconclusive (p >= 0.05)"
    assert ablations.claim_verdict([(10, 0, 6, 0), (12, 1, 6, 0)]) == "inconclusive (2 of 3 seeds)"
    assert ablations.claim_verdict([(10, 0, 6, 0), (12, 1, 6, 0)], min_seeds=2) == "reproduced"
    assert ablations.claim_verdict([]) == "not measured"


def test_flip_counts_pair_episodes_and_scenes():
    # scenes of 2 episodes: scene 0 loses a failure, scene 1 gains one, scene 2 loses two
    ref, other = outcomes("100011"), outcomes("000100")
    assert ablations.flip_counts(ref, other) == (3, 1, 2, 1)
    assert ablations.shown_flips((3, 1, 2, 1)) == "3 / 1, 0.62; scenes 2 / 1, 1"


def test_records_of_the_old_held_out_set_get_their_scenes_from_its_layout():
    old = {"metrics": {}, "is_counted": "1" * 32, "is_failed": "1" + "0" * 31}
    assert ablations.record_outcomes(old).scene == tuple(f"scene {i // 16}" for i in range(32))
    assert ablations.record_outcomes(old).driving_score is None


def test_spread_is_mean_and_range():
    assert ablations.spread([26.0, 18.0, 31.0], 1) == "25.0 (18.0-31.0)"
    assert ablations.spread([0.5], 3) == "0.500" and ablations.spread([], 1) == "-"


def l_geo_record(seed: int, rf: list[float], geo: list[float], every: int = 100) -> dict:
    """One seed of ``l_geo_run``: 3 s ADE at steps ``every``, 2 ``every``, ... per method; the final metrics are the
    last point."""
    def method(curve: list[float]) -> dict:
        return {"val/ade_3s": curve[-1], "val/ade_6s": 2 * curve[-1], "val/fde_6s": 4 * curve[-1], "fit_seconds": 60.0,
                "val_curve": [[every * (i + 1), ade, 2 * ade] for i, ade in enumerate(curve)]}
    return {"kind": "l_geo", "seed": seed, "steps": every * len(rf), "command": f"c{seed}",
            "metrics": {"RF only (lambda_geo=0)": method(rf), "RF + L_geo (0.001)": method(geo)}}


def test_l_geo_table_gives_the_curve_its_flattening_and_the_verdict():
    records = [l_geo_record(0, [3.0, 2.0, 1.6, 1.5], [3.0, 2.0, 1.5, 1.4]),
               l_geo_record(1, [3.0, 2.0, 1.8, 1.72], [3.0, 2.0, 1.7, 1.6]),
               l_geo_record(2, [3.0, 2.0, 1.4, 1.34], [3.0, 2.0, 1.3, 1.2])]
    text = "\n".join(ablations.l_geo_table(records))
    assert "| 300 | 1.600 (1.400-1.800) | 1.500 (1.300-1.700) |" in text
    assert "| 400 | 1.520 (1.340-1.720) | 1.400 (1.200-1.600) |" in text
    # the last quarter of a 400-step budget starts at step 300: 1.52 / 1.6 - 1 = -5.0 %, 1.4 / 1.5 - 1 = -6.67 %
    assert "from step 300 to step 400: RF only (lambda_geo=0) -5.00 %, RF + L_geo (0.001) -6.67 %" in text
    assert "3 of 3 seeds -> **reproduced**" in text
    records[1] = l_geo_record(1, [3.0, 2.0, 1.8, 1.6], [3.0, 2.0, 1.7, 1.7])  # L_geo higher in seed 1
    assert "2 of 3 seeds -> **inconclusive**" in "\n".join(ablations.l_geo_table(records))
    flipped = [l_geo_record(r["seed"], [1.0], [1.1]) for r in records]
    assert "0 of 3 seeds -> **not reproduced**" in "\n".join(ablations.l_geo_table(flipped))
    assert "1 of 2 seeds -> **inconclusive (2 of 3 seeds)**" in "\n".join(ablations.l_geo_table(records[:2]))


def test_l_geo_budgets_side_by_side_say_which_budget_has_flattened():
    short = [l_geo_record(s, [3.0, 2.0, 1.6, 1.48], [3.0, 2.0, 1.5, 1.6]) for s in range(3)]  # 400 steps
    # 800 steps: RF only 1.30 -> 1.27 (-2.3 %), L_geo 1.25 -> 1.20 (-4.0 %) over steps 600 -> 800: flat
    long = [l_geo_record(s, [3.0, 2.0, 1.30, 1.27], [3.0, 2.0, 1.25, 1.20], every=200) for s in range(3)]
    text = "\n".join(ablations.l_geo_table(long, {400: short, 800: long}))
    assert "At 800 AVFE steps per run (`--l-geo-steps`" in text
    # 400 steps: 1.48 / 1.6 - 1 = -7.5 % and 1.6 / 1.5 - 1 = +6.7 %: not flat; L_geo lower in no seed
    assert "| 400 | 0, 1, 2 | 1.480 (1.480-1.480) | 1.600 (1.600-1.600) | 0 of 3 | not reproduced | -7.50 % / +6.67 % | no |" in text
    assert "| 800 | 0, 1, 2 | 1.270 (1.270-1.270) | 1.200 (1.200-1.200) | 3 of 3 | reproduced | -2.31 % / -4.00 % | yes |" in text
    assert "Every budget run" not in "\n".join(ablations.l_geo_table(long, {800: long}))  # one budget: no table
    pending = "\n".join(ablations.l_geo_table([], {400: short}))  # --l-geo-steps not run yet: the others still show
    assert "Not run yet at `--l-geo-steps`" in pending and "| 400 | 0, 1, 2 |" in pending


def test_oracle_filter_keeps_exactly_the_world_models_faithful_sessions():
    class Record:
        is_faithful = torch.tensor([[True, False, True], [False, False, True]])

    result = OracleFilter().filter(Record())
    assert torch.equal(result.is_faithful, Record.is_faithful) and bool(result.is_eligible.all())
    assert torch.isnan(result.score).all()


def test_run_config_applies_the_protocol_and_only_the_variants_knob(tmp_path):
    base = yaml.safe_load((REPO / "configs/grpo.yaml").read_text())
    row = ablations.ROWS["filter"]
    config = ablations.run_config(base, row.variants[1], 2, 40, tmp_path / "run", "p.ckpt", "a.ckpt")
    model = config["model"]["init_args"]
    # the AVFE filter reads every frame: its runs draw them all (observed_history None)
    assert model["world_model"]["init_args"] == {"chunk_frames": 12, "unfaithful_prob": 0.3, "seed": 2,
                                                 "observed_history": None}
    assert model["planner_checkpoint"] == "p.ckpt" and model["seed"] == 2 and config["seed_everything"] == 2
    assert config["trainer"]["max_steps"] == 40 and config["trainer"]["limit_val_batches"] == 0
    first, last = config["trainer"]["callbacks"]
    assert first == {"class_path": "roxdrive.callbacks.AVFEFilter", "init_args": {"eta": 0.75, "checkpoint": "a.ckpt"}}
    assert last["init_args"]["dirpath"] == str(tmp_path / "run" / "checkpoints")
    assert base["model"]["init_args"]["world_model"]["init_args"]["unfaithful_prob"] == 0.0  # base untouched
    # the same config is the same run whichever row names it: G = 8 at 8 scenes is the base's "all rollouts"
    same = [ablations.run_config(base, v, 0, 40, tmp_path / name, "p", "a") for v, name in
            ((ablations.ALL_ROLLOUTS, "x"), (ablations.ROWS["group_size_scenes"].variants[-1], "y"))]
    assert ablations.run_id(same[0], []) == ablations.run_id(same[1], [])
    assert ablations.run_id(same[0], []) != ablations.run_id(same[0], ["--model.init_args.optimisation.lr", "1e-4"])
    assert ablations.run_id(same[0], []) != ablations.run_id(config, [])
    # the loader's worker count and streamed renderers move work between cores, not numbers: the same run
    loader = ablations.run_config(base, ablations.ALL_ROLLOUTS, 0, 40, tmp_path / "z", "p", "a")
    loader["data"]["init_args"] |= {"num_workers": 0, "stream_renderers": False}
    assert ablations.run_id(loader, []) == ablations.run_id(same[0], [])
    # so do the world model's drawn frames: the planner sees the same ones
    assert same[0]["model"]["init_args"]["world_model"]["init_args"]["observed_history"] == [3, 4]
    loader["model"]["init_args"]["world_model"]["init_args"]["observed_history"] = None
    assert ablations.run_id(loader, []) == ablations.run_id(same[0], [])
    loader["data"]["init_args"]["batch_size"] = 32
    assert ablations.run_id(loader, []) != ablations.run_id(same[0], [])


def test_report_finds_each_rows_runs_by_identity_not_by_variant_name(tmp_path):
    """G = 2 is a variant of both G rows (8 scenes / 32 scenes per update): only the row whose run is stored shows
    it; G = 8 at 8 scenes is the same run in both rows."""
    base_config = REPO / "configs/grpo.yaml"
    base = yaml.safe_load(base_config.read_text())
    args = argparse.Namespace(results=tmp_path / "results", runs=tmp_path / "runs",
                              doc=tmp_path / "results.md", updates=40, l_geo_steps=2000, only=[],
                              base_config=base_config, planner_checkpoint="p.ckpt", avfe_checkpoint="a.ckpt",
                              fit_overrides=[], jobs=2, set_name="eval_dev", figures=tmp_path / "figures")
    folder = args.results / "eval_dev"
    folder.mkdir(parents=True)
    pretrained = outcomes("1111").to_record() | {"episodes": 4, "planner": "p"}
    pretrained["metrics"] = {f"closed_loop/{k}": 4.0 for k, _, _ in ablations.COLUMNS}
    (folder / "pretrained.json").write_text(json.dumps(pretrained))
    scenes_row = ablations.ROWS["group_size_scenes"]
    for variant, failed, rows in ((scenes_row.variants[0], "1100", ["group_size_scenes"]),  # G = 2
                                  (scenes_row.variants[-1], "1000", ["group_size_scenes", "group_size_budget"])):
        config = ablations.run_config(base, variant, 0, 40, args.runs, "p.ckpt", "a.ckpt")
        rid = ablations.run_id(config, [])
        record = outcomes(failed).to_record() | {
            "kind": "grpo", "id": rid, "seed": 0, "updates": 40, "episodes": 4, "variant_names": [variant.name],
            "row_keys": rows, "wall_s": 60.0}
        record["metrics"] = {f"closed_loop/{k}": float(failed.count("1")) for k, _, _ in ablations.COLUMNS}
        (folder / f"{rid}.json").write_text(json.dumps(record))
    ablations.write_report(args)
    doc = args.doc.read_text()
    assert "# Read on the development set" in doc and (args.figures / "ablation_group_size_scenes_eval_dev.png").is_file()
    budget = doc[doc.index("(`--only group_size_budget`)"):doc.index("(`--only group_size_scenes`)")]
    scenes = doc[doc.index("(`--only group_size_scenes`)"):]
    assert "| G = 2 | group.size 2, selection.scenes_per_update 32 | not run |" in budget
    assert "| G = 8 | group.size 8, selection.scenes_per_update 8 | 0 | 1.0 |" in budget
    assert "| G = 2 | group.size 2, selection.scenes_per_update 8 | 0 | 2.0 |" in scenes
    assert "| G = 6 < G = 2 | paper: failures fall with G | - | **not measured** |" in budget


def tiny_configs(root: Path, world: dict) -> tuple[Path, Path]:
    """A GRPO base config and a held-out eval config on the tiny world (a held-out test scene is added)."""
    write_scene(straight_scene("e_car", car_x=18.0, split="test", T=120), Path(world["data"]) / "e_car.npz")
    write_index(Path(world["data"]))
    camera = {"height": TINY_CAMERA.height, "width": TINY_CAMERA.width}
    data = {"class_path": "roxdrive.datamodules.DrivingDataModule",
            "init_args": {"source": "scenes", "root": world["data"], "task": "closed_loop", "batch_size": 2,
                          "num_workers": 0, "image_height": camera["height"], "image_width": camera["width"],
                          "future_frames": N, "rollout_frames": CHUNK * STEPS, "window_stride": 30}}
    base = {"model": {"class_path": "roxdrive.stages.grpo.GRPOModule",
                      "init_args": {"planner_checkpoint": "set by the driver",
                                    "world_model": {"class_path": "roxdrive.world_model.EmbeddedWorldModel",
                                                    "init_args": {"camera": camera, "chunk_frames": CHUNK}},
                                    "group": {"size": 2, "steps": STEPS}, "validation": {"episodes_per_scene": 1},
                                    "picture_every_n_updates": 0}},
            "data": data, "trainer": {"accelerator": "cpu", "devices": 1, "num_sanity_val_steps": 0,
                                      "enable_progress_bar": False, "log_every_n_steps": 1}}
    held_out = {"model": {"class_path": "roxdrive.stages.evaluation.ClosedLoopEvalModule",
                          "init_args": {"planner": "unused", "preset": "embedded", "episodes_per_scene": 8,
                                        "episode_stride": 6}},
                "data": data}
    (root / "base.yaml").write_text(yaml.safe_dump(base))
    (root / "eval.yaml").write_text(yaml.safe_dump(held_out))
    return root / "base.yaml", root / "eval.yaml"


def test_every_stored_run_is_found_by_the_current_configs_run_ids():
    """The cache of trained runs keys on ``run_id``: renaming a class (``callbacks.AVFEFilter`` became
    ``roxdrive.callbacks.AVFEFilter``) must not orphan the stored records, so every stored GRPO record under
    benchmarks/results/ablations/*/ is some (row, variant, seed)'s run of today's configs, and a config is the same
    run under either name of its classes."""
    base = yaml.safe_load((REPO / "configs/grpo.yaml").read_text())
    stored = {path.stem: record for path in (REPO / "benchmarks/results/ablations").glob("*/*.json")
              if (record := json.loads(path.read_text())).get("kind") == "grpo"}
    assert len(stored) >= 40 and all(rid == record["id"] for rid, record in stored.items())
    seeds = sorted({record["seed"] for record in stored.values()})
    ids = {ablations.run_id(ablations.run_config(base, variant, seed, 40, REPO / "runs/ablations",
                                                 "runs/pretrain/checkpoints/last.ckpt",
                                                 "runs/avfe/checkpoints/last.ckpt"), [])
           for row in ablations.ROWS.values() for variant in row.variants for seed in seeds}
    assert sorted(set(stored) - ids) == []
    config = ablations.run_config(base, ablations.ROWS["filter"].variants[1], 0, 40, REPO / "r", "p", "a")
    old = json.loads(json.dumps(config).replace('"roxdrive.callbacks.', '"callbacks.')
                     .replace('"roxdrive.datamodules.', '"datamodules.'))
    assert old != config and old["trainer"]["callbacks"][0]["class_path"] == "callbacks.AVFEFilter"
    assert ablations.run_id(old, []) == ablations.run_id(config, [])


def test_the_driver_writes_paired_tables_end_to_end(tmp_path):
    world = make_world(tmp_path)
    base, held_out = tiny_configs(tmp_path, world)
    out = tmp_path / "out"
    command = [sys.executable, str(REPO / "benchmarks/ablations.py"), "--only", "filter", "hard_scene", "--seeds", "0",
               "--updates", "2", "--episodes", "8", "--jobs", "2", "--base-config", str(base), "--eval-config",
               str(held_out), "--planner-checkpoint", world["planner"], "--avfe-checkpoint", world["avfe"],
               "--results", str(out / "results"), "--runs", str(out / "runs"), "--figures", str(out / "figures"),
               "--doc", str(out / "results.md")]
    res = subprocess.run(command, cwd=REPO, capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    assert "5 GRPO runs" in res.stdout and "total wall time" in res.stdout

    records = [json.loads(p.read_text()) for p in (out / "results" / "data").glob("*.json") if p.stem != "pretrained"]
    assert len(records) == 5 and all(r["episodes"] == 8 and len(r["is_failed"]) == 8 for r in records)
    assert all(0 <= r["train"]["train/kept_fraction"] <= 1 for r in records)  # the training log is summarised
    by_name = {name: r for r in records for name in r["variant_names"]}
    assert set(by_name) == {"all rollouts", "AVFE, eta 0.75", "oracle filter", "queue off", "queue on"}
    config = yaml.safe_load((out / "runs" / by_name["oracle filter"]["id"] / "config.yaml").read_text())
    assert config["trainer"]["callbacks"][0]["class_path"] == "roxdrive.callbacks.OracleFilter"

    doc = (out / "results.md").read_text()
    assert "## AVFE filter vs all rollouts vs the oracle filter (`--only filter`)" in doc
    assert "## hard-scene revision (Eq. 12) on / off" in doc and "8 greedy episodes on 1 scenes" in doc
    # every pairing in the doc is recomputed here from the stored per-episode outcomes
    ref = ablations.record_outcomes(by_name["all rollouts"])
    for name in ("AVFE, eta 0.75", "oracle filter"):
        mine = ablations.record_outcomes(by_name[name])
        fewer = sum(r and not m for r, m in zip(ref.is_failed.tolist(), mine.is_failed.tolist(), strict=True))
        more = sum(m and not r for r, m in zip(ref.is_failed.tolist(), mine.is_failed.tolist(), strict=True))
        p = min(1.0, 2 * sum(math.comb(fewer + more, i) for i in range(min(fewer, more) + 1)) / 2 ** (fewer + more))
        scene_fewer, scene_more = int(fewer > more), int(more > fewer)  # one held-out scene
        line = next(ln for ln in doc.splitlines() if ln.startswith(f"| {name} |"))
        assert f"| s0: {fewer} / {more}, {p:.2g}; scenes {scene_fewer} / {scene_more}," in line
    assert doc.count("| **inconclusive (1 of 3 seeds)** |") == 4  # three filter claims, one hard-scene claim

    again = subprocess.run(command, cwd=REPO, capture_output=True, text=True, timeout=300)
    assert again.returncode == 0 and "0 GRPO runs" in again.stdout  # finished runs are not trained again
    report = subprocess.run([*command[:-1], str(out / "again.md"), "--report"], cwd=REPO, capture_output=True,
                            text=True, timeout=120)
    assert report.returncode == 0 and (out / "again.md").read_text() == doc  # the report alone, from the files


def test_avfe_ablation_validation_curve_records_and_prints_every_validation(capsys):
    from types import SimpleNamespace

    spec = importlib.util.spec_from_file_location("avfe_ablation", REPO / "benchmarks/avfe_ablation.py")
    avfe_ablation = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(avfe_ablation)
    curve = avfe_ablation.ValidationCurve()
    module = SimpleNamespace(hparams=SimpleNamespace(lambda_geo=1e-3))
    metrics = {"val/ade_3s": torch.tensor(1.25), "val/ade_6s": torch.tensor(2.5)}
    curve.on_validation_end(SimpleNamespace(sanity_checking=True, global_step=0, callback_metrics=metrics), module)
    assert curve.points == [] and capsys.readouterr().out == ""  # the sanity check is not a point of the curve
    curve.on_validation_end(SimpleNamespace(sanity_checking=False, global_step=400, callback_metrics=metrics), module)
    assert curve.points == [[400, 1.25, 2.5]]
    assert capsys.readouterr().out.startswith("lambda_geo 0.001 step 400: 3 s ADE 1.250 m, 6 s ADE 2.500 m, ")
