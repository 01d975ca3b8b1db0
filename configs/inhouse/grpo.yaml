# Stage 2 on an in-house dataset in the canonical scene format (docs/scenes.md), cluster settings (paper App.
# F, in-house paragraph): global scene batch 10, G = 4 independent world-model sessions per
# scene (sample mode), up to 80 future frames as 10 decision steps x 8 frames, beta 0.01, lambda 1e-3, alpha 1.0,
# A_max 3.0, temperature 1.0, AdamW 1e-4 (no decay milestones given), gradient clipping 1.0, 2K updates (up to 20K
# scenes), hard-scene queue of size 4 with at most 10 steps per hard scene, the centering reward with clearance-gated
# progress (ScorerConfig.inhouse), and a planner with 3,394 anchors (RAD's vocabulary; checked against the file).
# After the in-house imitation checkpoint (20K iterations at batch 32) and AVFE:
#   python train.py fit --config configs/inhouse/grpo.yaml
#   python train.py fit --config configs/inhouse/grpo.yaml --ckpt_path runs/inhouse/grpo/checkpoints/last.ckpt
# The paper's world model is X-World; plug an adapter in as model.init_args.world_model (and val_world_model)
# following docs/world_models.md. The embedded log-replay renderer below is the stand-in that runs without one.
# 5 GPUs x 2 nodes x 1 scene = global scene batch 10; a scene's 4 sessions stay on its GPU.
model:
  class_path: roxdrive.stages.grpo.GRPOModule
  init_args:
    planner_checkpoint: runs/inhouse/pretrain/checkpoints/last.ckpt
    vocabulary: runs/inhouse/pretrain/vocabulary.npz   # K = 3394
    world_model:
      class_path: roxdrive.world_model.EmbeddedWorldModel
      init_args:
        camera: {height: 256, width: 512}
        chunk_frames: 8
        unfaithful_prob: 0.0
    group:
      mode: sample
      size: 4
      steps: 10                  # 10 x 8 frames = 80 future frames
      temperature: 1.0
    scorer_preset: inhouse
    advantage:
      gamma: 0.99
      a_max: 3.0
    regularisation:
      beta: 0.01
      lam: 1.0e-3
    optimisation:
      lr: 1.0e-4
      backbone_lr_scale: 0.1
      weight_decay: 0.01
      lr_milestones: []
      lr_values: []
      gradient_clip: 1.0
    validation:
      episode_stride: 80
    picture_every_n_updates: 100
data:
  class_path: roxdrive.datamodules.DrivingDataModule
  init_args:
    source: scenes
    root: data/inhouse
    task: closed_loop
    image_height: 256
    image_width: 512
    future_frames: 36          # = the planner's horizon
    rollout_frames: 80
    batch_size: 1              # scenes per GPU
    num_workers: 2
    scene_cache: 32
trainer:
  accelerator: gpu
  devices: 5
  num_nodes: 2
  strategy: ddp
  max_steps: 2000
  max_epochs: -1
  val_check_interval: 100
  check_val_every_n_epoch: null
  num_sanity_val_steps: 0
  log_every_n_steps: 1
  logger:
    class_path: lightning.pytorch.loggers.WandbLogger
    init_args: {project: roxdrive, name: inhouse-grpo, save_dir: runs/inhouse/grpo, offline: true}
  callbacks:
    - class_path: roxdrive.callbacks.AVFEFilter
      init_args: {checkpoint: runs/inhouse/avfe/checkpoints/last.ckpt, eta: 0.75, min_speed: 0.6}
    - class_path: roxdrive.callbacks.HardSceneQueue
      init_args: {size: 4, every_n_updates: 4, max_steps_per_scene: 10, alpha: 1.0, gradient_clip: 1.0}
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args: {dirpath: runs/inhouse/grpo/checkpoints, save_last: true, enable_version_counter: false, every_n_train_steps: 100}
