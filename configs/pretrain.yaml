# Stage 0: imitation pre-training of the built-in camera planner on the embedded synthetic world
# (paper Alg. 1 line 1; App. F: anchor-selection + offset regression heads).
#   OMP_NUM_THREADS=1 python train.py fit --config configs/pretrain.yaml   # 4.6 min on 2 shared CPU cores
#   (without OMP_NUM_THREADS=1 the main process's 2 intra-op threads fight the 2 loader workers: 12.8 min)
#   python train.py validate --config configs/pretrain.yaml --ckpt_path runs/pretrain/checkpoints/last.ckpt
# The vocabulary (K = num_anchors) is k-means-built from the training split into runs/pretrain/vocabulary.npz on
# first use; the checkpoint is runs/pretrain/checkpoints/last.ckpt (read by configs/grpo.yaml and configs/eval.yaml).
model:
  class_path: roxdrive.stages.pretrain.PlannerPretrainModule
  init_args:
    planner:
      class_path: roxdrive.planner.CameraPlanner
      init_args:
        num_anchors: 128
        horizon: 36            # = data future_frames (3 s at 12 Hz)
        history_frames: 3      # = data history_frames
        cameras: 1
    vocabulary: runs/pretrain/vocabulary.npz
    lr: 2.0e-3
data:
  class_path: roxdrive.datamodules.DrivingDataModule
  init_args:
    source: synthetic
    root: data/synthetic
    task: imitation
    batch_size: 16
    num_workers: 2
    scene_cache: 64            # keep every scene's renderer per worker (building one takes ~2 s)
trainer:
  accelerator: cpu
  devices: 1
  max_epochs: 6
  log_every_n_steps: 10
  logger:
    class_path: lightning.pytorch.loggers.WandbLogger
    init_args: {project: roxdrive, name: pretrain, save_dir: runs/pretrain, offline: true}
  callbacks:
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      # no monitor: every epoch overwrites last.ckpt, so it always holds the final weights
      init_args: {dirpath: runs/pretrain/checkpoints, save_last: true, enable_version_counter: false}
    - class_path: lightning.pytorch.callbacks.LearningRateMonitor
      init_args: {logging_interval: step}
