# Stage 0 on nuScenes, cluster settings: imitation pre-training of the camera planner on converted nuScenes
# (paper Alg. 1 line 1; App. F: 3,394 anchors, anchor-selection + offset heads,
# 20K iterations at batch size 32 for the in-house imitation checkpoints).
# Convert first (docs/nuscenes.md), then on a GPU node:
#   python -m roxdrive.scenes convert-nuscenes --dataroot /data/nuscenes --version v1.0-trainval --out data/nuscenes_canonical
#   python train.py fit --config configs/nuscenes/pretrain.yaml
#   python train.py validate --config configs/nuscenes/pretrain.yaml --ckpt_path runs/nuscenes/pretrain/checkpoints/last.ckpt
# 8 GPUs x batch 4 = global batch 32; 20,000 optimizer steps. The vocabulary is k-means-built from the converted
# training split on first use (K = num_anchors, n_init 4; minutes on CPU for ~28K windows).
model:
  class_path: roxdrive.stages.pretrain.PlannerPretrainModule
  init_args:
    planner:
      class_path: roxdrive.planner.CameraPlanner
      init_args:
        num_anchors: 3394      # the paper's anchor count (RAD's vocabulary size)
        horizon: 36            # = data future_frames (3 s at 12 Hz)
        history_frames: 3      # = data history_frames
        cameras: 1             # = len(data cameras)
        channels: [64, 128, 256, 256]
        hidden_dim: 256
    vocabulary: runs/nuscenes/pretrain/vocabulary.npz
    lr: 2.0e-4
    weight_decay: 0.01
data:
  class_path: roxdrive.datamodules.DrivingDataModule
  init_args:
    source: nuscenes
    root: data/nuscenes_canonical
    task: imitation
    cameras: [CAM_FRONT]
    image_height: 256
    image_width: 512
    batch_size: 4              # per GPU
    num_workers: 8
    scene_cache: 32
trainer:
  accelerator: gpu
  devices: 8
  strategy: ddp
  precision: bf16-mixed
  max_steps: 20000
  max_epochs: -1
  val_check_interval: 2000
  check_val_every_n_epoch: null
  gradient_clip_val: 1.0
  log_every_n_steps: 50
  logger:
    class_path: lightning.pytorch.loggers.WandbLogger
    init_args: {project: roxdrive, name: nuscenes-pretrain, save_dir: runs/nuscenes/pretrain, offline: true}
  callbacks:
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args: {dirpath: runs/nuscenes/pretrain/checkpoints, save_last: true, enable_version_counter: false,
                  every_n_train_steps: 2000}     # no monitor: last.ckpt always holds the latest weights
    - class_path: lightning.pytorch.callbacks.LearningRateMonitor
      init_args: {logging_interval: step}
