"""VLAPlanner on tiny random-weight Qwen2.5-VL, Qwen3-VL and Gemma-3 models (tests/vla_models.py): the prompt,
image-token and pooling rules against hand values, the Planner contract, the fine-tuning modes, and the whole
path pretrain (train.py fit) -> GRPO (sample and tree) -> configs/eval.yaml on the tiny GRPO world."""

from dataclasses import replace
from pathlib import Path

import pytest
import torch

pytest.importorskip("transformers")
pytest.importorskip("peft")

import lightning.pytorch as pl  # noqa: E402
import yaml  # noqa: E402
from closed_loop_scenes import TINY_CAMERA, straight_scene  # noqa: E402
from grpo_world import CHUNK, STEPS, N, anchors, datamodule, make_world  # noqa: E402
from lightning.pytorch.callbacks import ModelCheckpoint  # noqa: E402
from vla_models import FAMILIES, build  # noqa: E402

import train  # noqa: E402
from roxdrive import grpo  # noqa: E402
from roxdrive.batches import Observation  # noqa: E402
from roxdrive.checkpoints import load_planner  # noqa: E402
from roxdrive.evaluation import ClosedLoopEvaluator  # noqa: E402
from roxdrive.grpo_update import GroupConfig, OptimisationConfig, RegularisationConfig  # noqa: E402
from roxdrive.planner import parameter_groups  # noqa: E402
from roxdrive.scenes import write_index, write_scene  # noqa: E402
from roxdrive.scoring import ScorerConfig  # noqa: E402
from roxdrive.stages.grpo import GRPOModule  # noqa: E402
from roxdrive.vla import COMMAND_WORDS, ImageTokens, VLAPlanner, expand_images, format_prompt, pool_hidden  # noqa: E402
from roxdrive.vocabulary import save_vocabulary  # noqa: E402
from roxdrive.world_model import EmbeddedWorldModel  # noqa: E402

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def models(tmp_path_factory) -> dict[str, str]:
    root = tmp_path_factory.mktemp("vla_models")
    return {family: str(build(family, root / family)) for family in FAMILIES}


def planner(path: str, **kwargs) -> VLAPlanner:
    torch.manual_seed(0)
    out = VLAPlanner(path, **{"num_anchors": 4, "horizon": N, "history_frames": 3, **kwargs})
    out.set_vocabulary(anchors())
    return out


def observation(b: int = 3, seed: int = 0) -> Observation:
    g = torch.Generator().manual_seed(seed)
    return Observation(frames=torch.rand(b, 3, 1, 3, TINY_CAMERA.height, TINY_CAMERA.width, generator=g),
                       speed=torch.linspace(0.0, 9.0, b), acceleration=torch.linspace(-1.0, 1.0, b),
                       command=torch.arange(b) % 3, scene_id=[f"s{i}" for i in range(b)])


# ---------------------------------------------------------------------------------------------- rules
def test_prompt_image_tokens_and_pooling_by_hand():
    assert format_prompt("{command} at {speed:.1f} m/s, {acceleration:+.2f}", 2, 6.25, -0.5) == \
        "turn right at 6.2 m/s, -0.50"
    assert COMMAND_WORDS[0] == "turn left"
    with pytest.raises(ValueError, match="command=3"):
        format_prompt("{command}", 3, 0.0, 0.0)
    gemma = ImageTokens("<boi>", "<img>", "\n<boi>", "<eoi>\n", "token_type_ids")
    assert expand_images("a<boi>b<boi>c", gemma, [2, 1]) == "a\n<boi><img><img><eoi>\nb\n<boi><img><eoi>\nc"
    with pytest.raises(ValueError, match="wrote 1 image placeholders"):
        expand_images("a<boi>b", gemma, [2, 1])

    hidden = torch.randn(3, 5, 4)
    mask = torch.tensor([[1, 1, 1, 0, 0], [0, 0, 1, 1, 1], [1, 1, 1, 1, 1]])  # right, left and no padding
    last = torch.stack([hidden[0, 2], hidden[1, 4], hidden[2, 4]])
    mean = torch.stack([hidden[0, :3].mean(0), hidden[1, 2:].mean(0), hidden[2].mean(0)])
    torch.testing.assert_close(pool_hidden(hidden, mask, "last"), last)
    torch.testing.assert_close(pool_hidden(hidden, mask, "mean"), mean)


def test_bad_arguments_are_clear_errors(models, tmp_path):
    with pytest.raises(ValueError, match="prompt_template.*does not format"):
        planner(models["qwen3_vl"], prompt_template="{heading}")
    with pytest.raises(ValueError, match=r"camera_indices=\[1\].*fine_tuning='adapter'"):
        planner(models["qwen3_vl"], fine_tuning="adapter", camera_indices=[1])
    with pytest.raises(ValueError, match="cannot load"):
        planner(str(tmp_path / "missing"))
    with pytest.raises(ValueError, match=r"obs.frames must have shape \[B, T_h=3"):
        planner(models["qwen3_vl"])(replace(observation(), frames=torch.rand(3, 2, 1, 3, 16, 32)))


# ------------------------------------------------------------------------------------------- contract
@pytest.mark.parametrize("family", FAMILIES)
def test_contract_inputs_and_batching(models, family):
    vla = planner(models[family]).eval()
    obs = observation()
    with torch.no_grad():
        out = vla(obs)
        assert out.trajectories.shape == (3, 4, N, 3) and out.logits.shape == (3, 4)
        torch.testing.assert_close(out.trajectories, anchors().expand(3, -1, -1, -1))  # offsets start at zero
        alone = vla(replace(obs, frames=obs.frames[1:2], speed=obs.speed[1:2], acceleration=obs.acceleration[1:2],
                            command=obs.command[1:2], scene_id=obs.scene_id[1:2]))
        # one padded batch gives every row what it gets on its own (the update re-runs states in other batches)
        torch.testing.assert_close(alone.logits, out.logits[1:2], atol=1e-5, rtol=1e-5)
        turned = vla(replace(obs, command=(obs.command + 1) % 3))
        other_frames = vla(replace(obs, frames=observation(seed=1).frames))
    assert (turned.logits - out.logits).abs().amax(-1).min() > 1e-6  # every row reads its command
    assert (other_frames.logits - out.logits).abs().amax(-1).min() > 1e-6  # and its frames
    text = vla.tokenizer.decode(vla.encode_inputs(obs)["input_ids"][0])
    assert "turn left" in text and "go straight" not in text  # row 0's command (0) went into its prompt


@pytest.mark.parametrize("family", FAMILIES)
@pytest.mark.parametrize("fine_tuning", ["full", "frozen", "lora"])
def test_parameter_groups_partition_the_trainable_parameters(models, family, fine_tuning):
    vla = planner(models[family], fine_tuning=fine_tuning)
    head, backbone = vla.head_parameters(), vla.backbone_parameters()
    trainable = {id(p) for p in vla.parameters() if p.requires_grad}
    assert {id(p) for p in head}.isdisjoint({id(p) for p in backbone})
    assert {id(p) for p in head} | {id(p) for p in backbone} == trainable
    names = {id(p): n for n, p in vla.named_parameters()}
    in_backbone = [names[id(p)] for p in backbone if names[id(p)].startswith("backbone.")]
    if fine_tuning == "full":
        assert len(in_backbone) == sum(1 for _ in vla.backbone.parameters())
    elif fine_tuning == "frozen":
        assert not in_backbone
    else:
        assert in_backbone and all("lora_" in n for n in in_backbone)
    groups = parameter_groups(vla, 1e-4)
    assert [g["lr"] for g in groups] == pytest.approx([1e-4, 1e-5])  # backbone at 0.1x, as in the paper


@pytest.mark.parametrize("family", FAMILIES)
def test_lora_step_trains_adapters_and_leaves_base_weights(models, family):
    vla = planner(models[family], fine_tuning="lora")
    base = {n: p.detach().clone() for n, p in vla.backbone.named_parameters() if "lora_" not in n}
    lora = {n: p.detach().clone() for n, p in vla.backbone.named_parameters() if "lora_" in n}
    optimizer = torch.optim.AdamW(parameter_groups(vla, 1e-2))
    for _ in range(2):  # LoRA B starts at zero: the A matrices move only from the second step on
        optimizer.zero_grad()
        vla(observation()).logits.logsumexp(-1).sum().backward()
        optimizer.step()
    after = dict(vla.backbone.named_parameters())
    assert base and lora  # both kinds exist: the checks below are not over empty dicts
    assert all(torch.equal(after[n], v) for n, v in base.items())
    assert all(not torch.equal(after[n], v) for n, v in lora.items())


# ------------------------------------------------------------------------------- pretrain -> GRPO -> eval
@pytest.fixture(scope="module")
def pretrained(models, tmp_path_factory) -> dict:
    """``python train.py fit`` (in process) on configs/inhouse/pretrain_vla.yaml's model block with the tiny
    Qwen3-VL (LoRA), on the tiny GRPO world's scenes (and a test-split scene), for 3 steps."""
    root = tmp_path_factory.mktemp("vla_pretrain")
    world = make_world(root)
    write_scene(straight_scene("e_car", car_x=20.0, split="test"), Path(world["data"]) / "e_car.npz")
    write_index(Path(world["data"]))  # a test split for configs/eval.yaml
    vocabulary = save_vocabulary(root / "vocabulary.npz", anchors().numpy(), 12.0, "test", 0, 1)
    config = yaml.safe_load((REPO / "configs/inhouse/pretrain_vla.yaml").read_text())
    model = config["model"]["init_args"]
    model["planner"]["init_args"] |= dict(model_name_or_path=models["qwen3_vl"], num_anchors=4, horizon=N,
                                          fine_tuning="lora", gradient_checkpointing=False, bf16_autocast=False)
    model |= dict(vocabulary=str(vocabulary), log_baseline=False)
    config["data"]["init_args"] = dict(source="scenes", root=world["data"], task="imitation", batch_size=2,
                                       num_workers=0, image_height=TINY_CAMERA.height, image_width=TINY_CAMERA.width,
                                       future_frames=N)
    config["trainer"] = dict(accelerator="cpu", devices=1, max_steps=3, logger=False, enable_progress_bar=False,
                             limit_val_batches=0, default_root_dir=str(root), callbacks=[
                                 {"class_path": "lightning.pytorch.callbacks.ModelCheckpoint",
                                  "init_args": {"dirpath": str(root / "ckpt"), "save_last": True}}])
    path = root / "pretrain_vla.yaml"
    path.write_text(yaml.safe_dump(config))
    cli = train.main(["fit", "--config", str(path)])
    assert cli.trainer.global_step == 3
    return dict(world, planner=str(root / "ckpt" / "last.ckpt"), root=root)


def grpo_module(pretrained, **kwargs) -> GRPOModule:
    wm = EmbeddedWorldModel(TINY_CAMERA, chunk_frames=CHUNK, seed=0)
    return GRPOModule(**{**dict(planner_checkpoint=pretrained["planner"], world_model=wm,
                                group=GroupConfig(size=3, steps=STEPS), picture_every_n_updates=0,
                                scorer_preset="inhouse", regularisation=RegularisationConfig(beta=0.01),
                                optimisation=OptimisationConfig(gradient_clip=1.0)), **kwargs})


def fit(module: GRPOModule, pretrained: dict, updates: int, callbacks=(), batch_size: int = 2) -> pl.Trainer:
    trainer = pl.Trainer(accelerator="cpu", devices=1, max_steps=updates, logger=False, enable_progress_bar=False,
                        enable_model_summary=False, num_sanity_val_steps=0, limit_val_batches=0,
                        default_root_dir=pretrained["root"], callbacks=list(callbacks))
    trainer.fit(module, datamodule(pretrained, batch_size=batch_size))
    return trainer


def vector(module) -> torch.Tensor:
    return torch.cat([p.detach().flatten() for p in module.parameters()])


def test_pretrained_checkpoint_rebuilds_the_planner(pretrained, models):
    vla = load_planner(pretrained["planner"])
    assert isinstance(vla, VLAPlanner) and vla.fine_tuning == "lora"
    assert vla.hparams["model_name_or_path"] == models["qwen3_vl"]
    torch.testing.assert_close(vla.vocabulary, anchors())


def test_grpo_sample_then_tree_trains_the_policy_only_and_reloads_into_eval(pretrained, tmp_path):
    module = grpo_module(pretrained)
    reference, policy = vector(module.reference), vector(module.policy)
    ckpt = ModelCheckpoint(dirpath=tmp_path / "ckpt", save_last=True)
    trainer = fit(module, pretrained, 2, [ckpt])
    assert module.updates == 2 and trainer.global_step == 2
    assert torch.equal(vector(module.reference), reference) and not torch.equal(vector(module.policy), policy)

    tree = grpo_module(pretrained, planner_checkpoint=str(tmp_path / "ckpt" / "last.ckpt"), group=GroupConfig(mode="tree", size=2, steps=STEPS))
    tree_reference, tree_policy = vector(tree.reference), vector(tree.policy)
    fit(tree, pretrained, 1, [ModelCheckpoint(dirpath=tmp_path / "tree", save_last=True)], batch_size=1)
    assert torch.equal(vector(tree.reference), tree_reference) and not torch.equal(vector(tree.policy), tree_policy)

    data = ["--data.init_args.source", "scenes", "--data.init_args.root", pretrained["data"],
            "--data.init_args.image_height", str(TINY_CAMERA.height), "--data.init_args.image_width",
            str(TINY_CAMERA.width), "--data.init_args.rollout_frames", str(CHUNK * STEPS)]
    cli = train.main(["test", "--config", "configs/eval.yaml", "--model.init_args.planner",
                      str(tmp_path / "tree" / "last.ckpt"), "--model.init_args.reference",
                      str(tmp_path / "ckpt" / "last.ckpt"), "--model.init_args.steps", str(STEPS),
                      "--model.init_args.chunk_frames", str(CHUNK), "--trainer.logger", "false",
                      "--trainer.default_root_dir", str(tmp_path / "eval"), *data])
    reloaded = cli.model.planner
    assert isinstance(reloaded, VLAPlanner) and torch.equal(vector(reloaded), vector(tree.policy))
    dm = datamodule(pretrained)
    dm.setup("fit")
    batch = next(iter(dm.train_dataloader()))
    records = []
    for vla in (tree.policy, reloaded):  # greedy rollouts of the trained policy and of its reloaded copy
        evaluator = ClosedLoopEvaluator(EmbeddedWorldModel(TINY_CAMERA, chunk_frames=CHUNK, seed=0), STEPS,
                                        ScorerConfig.inhouse(), history_frames=3, history_stride=4)
        records.append(evaluator(vla.eval(), batch.scenes, batch.start_frame))
    assert torch.equal(records[0].index, records[1].index)
    assert torch.equal(records[0].executed.nan_to_num(), records[1].executed.nan_to_num())


def test_update_log_prob_equals_the_rollout_log_prob(pretrained):
    module = grpo_module(pretrained)
    trainer = fit(module, pretrained, 1)
    batch = next(iter(trainer.datamodule.train_dataloader()))
    group = module.rule.rollout(batch)
    record = group.record
    rows = torch.nonzero(record.is_valid.flatten()).flatten()
    logits, _ = module.rule.policy_logits(record, group.state_of, rows)  # the states re-run in other batches
    recomputed = grpo.selected_logprob(logits, record.index.flatten()[rows])
    assert len(rows) >= 6 and logits.requires_grad
    torch.testing.assert_close(recomputed.detach(), record.log_prob.flatten()[rows].float(), atol=1e-5, rtol=1e-5)
