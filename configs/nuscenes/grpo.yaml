# Stage 2 on nuScenes, cluster settings: scene-level closed-loop GRPO (paper Sec. 4.3,
# Eqs. 8-13, Algorithms 1-2; App. F, nuScenes paragraph): a 48-frame horizon of two
# 24-frame rollouts, the planner enumerating 6 first-stage candidates and expanding each non-terminal one into 6
# more (a logical group of up to 6 x 6 = 36), global scene batch 4, gamma 0.99, beta 0.4, alpha 1.0, lambda 1e-3,
# A_max 3.0, temperature 1.0, AdamW 1e-4 (heads; 0.1x elsewhere), weight decay 0.01, 3e-5 after 50 updates and
# 1e-5 after 100, gradient clipping 10.0 (RL) / 30.0 (revision), revision every 4 updates, queue size 4, eta 0.75.
# After configs/nuscenes/pretrain.yaml and configs/nuscenes/avfe.yaml, on a GPU node:
#   python train.py fit --config configs/nuscenes/grpo.yaml
#   python train.py fit --config configs/nuscenes/grpo.yaml --ckpt_path runs/nuscenes/grpo/checkpoints/last.ckpt
# The paper's world model is X-World; plug an adapter in as model.init_args.world_model (and val_world_model)
# following docs/world_models.md. The embedded log-replay renderer below is the stand-in that runs without one.
# 4 GPUs x 1 scene = global scene batch 4; all 36 sessions of a scene stay on its GPU. The paper gives no nuScenes
# update count; 200 updates run well past both learning-rate milestones.
model:
  class_path: roxdrive.stages.grpo.GRPOModule
  init_args:
    planner_checkpoint: runs/nuscenes/pretrain/checkpoints/last.ckpt
    world_model:
      class_path: roxdrive.world_model.EmbeddedWorldModel
      init_args:
        camera: {height: 256, width: 512}
        chunk_frames: 24
        unfaithful_prob: 0.0
    group:
      mode: tree
      size: 6              # b: 6 candidates per stage, 6 x 6 = 36 per scene
      steps: 2                   # 2 x 24 frames = 48 frames (4 s)
      temperature: 1.0
    scorer_preset: nuscenes
    advantage:
      gamma: 0.99
      a_max: 3.0
    regularisation:
      beta: 0.4
      lam: 1.0e-3
    optimisation:
      lr: 1.0e-4
      backbone_lr_scale: 0.1
      weight_decay: 0.01
      lr_milestones: [50, 100]
      lr_values: [3.0e-5, 1.0e-5]
      gradient_clip: 10.0
    picture_every_n_updates: 25
data:
  class_path: roxdrive.datamodules.DrivingDataModule
  init_args:
    source: nuscenes
    root: data/nuscenes_canonical
    task: closed_loop
    cameras: [CAM_FRONT]
    image_height: 256
    image_width: 512
    future_frames: 36          # = the planner's horizon
    rollout_frames: 48
    batch_size: 1              # scenes per GPU
    num_workers: 2
    scene_cache: 32
trainer:
  accelerator: gpu
  devices: 4
  strategy: ddp
  max_steps: 200
  max_epochs: -1
  val_check_interval: 25
  check_val_every_n_epoch: null
  num_sanity_val_steps: 0
  log_every_n_steps: 1
  logger:
    class_path: lightning.pytorch.loggers.WandbLogger
    init_args: {project: roxdrive, name: nuscenes-grpo, save_dir: runs/nuscenes/grpo, offline: true}
  callbacks:
    - class_path: roxdrive.callbacks.AVFEFilter
      init_args: {checkpoint: runs/nuscenes/avfe/checkpoints/last.ckpt, eta: 0.75, min_speed: 0.6}
    - class_path: roxdrive.callbacks.HardSceneQueue
      init_args: {size: 4, every_n_updates: 4, max_steps_per_scene: 10, alpha: 1.0, gradient_clip: 30.0}
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args: {dirpath: runs/nuscenes/grpo/checkpoints, save_last: true, enable_version_counter: false, every_n_train_steps: 25}
