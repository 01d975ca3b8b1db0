# Closed-loop evaluation, nuScenes setting (paper Sec. 5, Table 3): 2 decision steps x 24 frames = 4 s,
# greedy argmax, the nuScenes scorer (4.084 m x 1.85 m ego box shifted 0.5 m, clearance column), on the converted
# nuScenes test split (docs/nuscenes.md). After the nuScenes pretrain (or GRPO) stage:
#   python train.py test --config configs/nuscenes/eval.yaml
#   python train.py test --config configs/nuscenes/eval.yaml --model.init_args.planner runs/nuscenes/grpo/checkpoints/last.ckpt
# The paper's world model plugs in as model.init_args.world_model (docs/world_model.md); the embedded log-replay
# renderer is the stand-in that runs without one.
model:
  class_path: roxdrive.stages.evaluation.ClosedLoopEvalModule
  init_args:
    planner: runs/nuscenes/pretrain/checkpoints/last.ckpt
    preset: nuscenes          # 2 x 24 frames, scorer_preset nuscenes
data:
  class_path: roxdrive.datamodules.DrivingDataModule
  init_args:
    source: nuscenes
    root: data/nuscenes_canonical
    task: closed_loop
    cameras: [CAM_FRONT]
    image_height: 256
    image_width: 512
    rollout_frames: 48
    batch_size: 4
    num_workers: 2
trainer:
  accelerator: auto
  devices: 1
  logger:
    class_path: lightning.pytorch.loggers.WandbLogger
    init_args: {project: roxdrive, name: nuscenes-eval, save_dir: runs/nuscenes/eval, offline: true}
