# Closed-loop evaluation on the embedded benchmark's DEVELOPMENT set (paper Sec. 5: evaluation metrics, Tables 3-4):
#   python train.py test --config configs/eval.yaml
# The development set: 200 scenes of generator seed 1 (no stage trains on it), 3 time-disjoint episodes each
# (starts 8, 98, 188: no two 4 s windows overlap) = 600 greedy episodes. Every knob is chosen on this set; the test
# set (configs/eval_test.yaml, seed 2, same shape) is read only to report a finished recipe (docs/grpo.md).
# The table pairs the planner with `reference` (the pretrained planner) on the same episodes: episode and scene flips,
# their exact sign tests and scene-bootstrap 95 % intervals of the failure-rate and DS differences.
# Another planner: --model.init_args.planner runs/pretrain/checkpoints/last.ckpt (a pretrain or grpo stage checkpoint)
# or --model.init_args.planner constant_velocity (the baseline). Presets: configs/nuscenes/eval.yaml (2 x 24),
# configs/inhouse/eval.yaml (10 x 8). Prints the table, writes closed_loop.csv / closed_loop.md and bev/*.png into
# runs/eval, logs BEV pictures to wandb. Several planners in one table, and Table 2 (action following):
#   python -m roxdrive.evaluation closed-loop --planner runs/pretrain/checkpoints/last.ckpt constant_velocity
#   python -m roxdrive.evaluation action-following --avfe runs/avfe/checkpoints/last.ckpt --unfaithful-prob 0 0.5
# See docs/world_model.md.
model:
  class_path: roxdrive.stages.evaluation.ClosedLoopEvalModule
  init_args:
    planner: runs/grpo/checkpoints/last.ckpt         # the post-trained policy (configs/grpo.yaml) ...
    preset: embedded          # 4 steps x 12 frames = 48 frames (4 s), greedy argmax
    reference: runs/pretrain/checkpoints/last.ckpt   # ... paired with the planner it was trained from (null: one row)
    episodes_per_scene: 3     # 3 episodes 90 frames apart per scene: 200 x 3 = 600 held-out episodes
    episode_stride: 90
data:
  class_path: roxdrive.datamodules.DrivingDataModule
  init_args:
    source: synthetic
    root: data/eval_dev       # the development set (docs/grpo.md): 200 scenes of generator seed 1, a seed no
    synthetic_seed: 1         # training path may draw (the dataset and the GRPO training stream are seed 0), all
    synthetic_scenes: 200     # in the test split; generated here on first use
    synthetic_split_fractions: [0.0, 0.0, 1.0]
    task: closed_loop
    batch_size: 8
    num_workers: 0
    rollout_frames: 48
trainer:
  accelerator: cpu
  devices: 1
  logger:
    class_path: lightning.pytorch.loggers.WandbLogger
    init_args: {project: roxdrive, name: eval, save_dir: runs/eval, offline: true}
