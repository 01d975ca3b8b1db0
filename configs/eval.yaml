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
data:
  class_path: datamodules.DrivingDataModule
  init_args:
    source: synthetic
    root: data/synthetic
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
