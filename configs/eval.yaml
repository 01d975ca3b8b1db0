# Closed-loop evaluation on the embedded benchmark (paper Sec. "Experiments": evaluation metrics, Tables 3-4):
#   python train.py test --config configs/eval.yaml
# The constant-velocity baseline: add --model.init_args.planner constant_velocity
# Prints the table, writes closed_loop.csv / closed_loop.md and bev/*.png into runs/eval, logs BEV pictures to wandb.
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
