# Stage 1 on nuScenes, cluster settings: the AVFE (paper Sec. 4.2, Eqs. 3, 5-7;
# App. F: lambda_geo 1e-3, lambda_psi 5, gate [0.2, 0.7], H = {0.5, 1, 2, 4, 6} s,
# beta_p 1 m, beta_psi 0.1 rad, one sigma per sequence from a logit-normal schedule with shift 10).
# Convert first (docs/nuscenes.md), then on a GPU node:
#   python -m roxdrive.scenes convert-nuscenes --dataroot /data/nuscenes --version v1.0-trainval --out data/nuscenes_canonical
#   python train.py fit --config configs/nuscenes/avfe.yaml
#   python train.py validate --config configs/nuscenes/avfe.yaml --ckpt_path runs/nuscenes/avfe/checkpoints/last.ckpt
# Windows of 73 front frames = the start frame + 72 frames (the paper's "6 s, 72 frames") = 72 action tokens, so
# every L_geo horizon up to 6 s and the 6 s ADE / FDE of Table 1 are covered. The paper's backbone is Cosmos3-Nano;
# here an ImageNet ResNet-50 per frame (`pip install roxdrive[vision]`) plus the built-in motion CNN. 8 GPUs x
# batch 4 = global batch 32 (the paper gives no AVFE step count or learning rate: these are ours).
model:
  class_path: roxdrive.stages.avfe.AVFEModule
  init_args:
    velocity_field:
      class_path: roxdrive.avfe.InverseDynamicsVelocityField
      init_args:
        backbone: torchvision:resnet50
        pretrained: true
        d_model: 512
        num_layers: 8
        num_heads: 8
        ff_mult: 4
        channels: [32, 64, 128, 256, 256]
        dropout: 0.1
    lambda_geo: 1.0e-3
    horizons_s: [0.5, 1.0, 2.0, 4.0, 6.0]
    lr: 1.0e-4
    weight_decay: 0.05
    warmup_steps: 1000
    plot_windows: 8
data:
  class_path: roxdrive.datamodules.DrivingDataModule
  init_args:
    source: nuscenes
    root: data/nuscenes_canonical
    task: inverse_dynamics
    cameras: [CAM_FRONT]
    window_frames: 73
    window_stride: 6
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
  max_steps: 30000
  max_epochs: -1
  val_check_interval: 2000
  check_val_every_n_epoch: null
  gradient_clip_val: 1.0
  log_every_n_steps: 50
  logger:
    class_path: lightning.pytorch.loggers.WandbLogger
    init_args: {project: roxdrive, name: nuscenes-avfe, save_dir: runs/nuscenes/avfe, offline: true}
  callbacks:
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args: {dirpath: runs/nuscenes/avfe/checkpoints, save_last: true, enable_version_counter: false, save_top_k: 1, monitor: val/ade_6s,
                  mode: min}
    - class_path: lightning.pytorch.callbacks.LearningRateMonitor
      init_args: {logging_interval: step}
