# Closed-loop evaluation on the embedded benchmark (paper Sec. 5: evaluation metrics, Tables 3-4):
#   python train.py test --config configs/eval.yaml
# Another planner: --model.init_args.planner runs/grpo/checkpoints/last.ckpt (a pretrain or grpo stage checkpoint)
# or --model.init_args.planner constant_velocity (the baseline). Presets: configs/nuscenes/eval.yaml (2 x 24),
# configs/inhouse/eval.yaml (10 x 8). Prints the table, writes closed_loop.csv / closed_loop.md and bev/*.png into
# runs/eval, logs BEV pictures to wandb. Several planners in one table, and Table 2 (action following):
#   python -m roxdrive.evaluation closed-loop --planner runs/pretrain/checkpoints/last.ckpt constant_velocity
#   python -m roxdrive.evaluation action-following --avfe runs/avfe/checkpoints/last.ckpt --unfaithful-prob 0 0.5
# See docs/world_model.md.
model:
  class_path: roxdrive.stages.evaluation.ClosedLoopEvalModule
  init_args:
    planner: runs/pretrain/checkpoints/last.ckpt
    preset: embedded          # 4 steps x 12 frames = 48 frames (4 s), greedy argmax
    episodes_per_scene: 16    # 16 episodes 12 frames apart per scene: 25 x 16 = 400 held-out episodes
    episode_stride: 12
data:
  class_path: datamodules.DrivingDataModule
  init_args:
    source: synthetic
    root: data/heldout        # the held-out benchmark (docs/grpo.md): 25 scenes of generator seed 1, a seed no
    synthetic_seed: 1         # stage draws from (the dataset and the GRPO training stream are seed 0), all in
    synthetic_scenes: 25      # the test split; generated here on first use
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
