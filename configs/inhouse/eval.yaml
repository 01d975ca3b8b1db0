# Closed-loop evaluation, in-house setting (paper Sec. 5, Table 4): 10 actions x 8 frames = 80 frames,
# greedy argmax, the in-house scorer (the vehicle's own box, centering column, clearance-gated progress), on an
# in-house dataset in the canonical scene format (docs/scenes.md). After the in-house pretrain (or GRPO) stage:
#   python train.py test --config configs/inhouse/eval.yaml
# The paper's world model (X-World) plugs in as model.init_args.world_model (docs/world_model.md); the embedded
# log-replay renderer is the stand-in that runs without one.
model:
  class_path: roxdrive.stages.evaluation.ClosedLoopEvalModule
  init_args:
    planner: runs/inhouse/pretrain/checkpoints/last.ckpt
    preset: inhouse           # 10 x 8 frames, scorer_preset inhouse
data:
  class_path: roxdrive.datamodules.DrivingDataModule
  init_args:
    source: scenes
    root: data/inhouse
    task: closed_loop
    image_height: 256
    image_width: 512
    rollout_frames: 80
    batch_size: 4
    num_workers: 2
trainer:
  accelerator: auto
  devices: 1
  logger:
    class_path: lightning.pytorch.loggers.WandbLogger
    init_args: {project: roxdrive, name: inhouse-eval, save_dir: runs/inhouse/eval, offline: true}
