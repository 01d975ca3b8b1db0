# lightning.pytorch==2.6.6
seed_everything: 0
trainer:
  accelerator: cpu
  strategy: auto
  devices: 1
  num_nodes: 1
  precision: null
  logger: false
  callbacks:
  - class_path: callbacks.AVFEFilter
    init_args:
      checkpoint: runs/avfe/checkpoints/last.ckpt
      eta: 0.75
      min_speed: 0.6
      frame_rate: 12.0
      sampler_steps: 10
      seed: 0
  - class_path: callbacks.HardSceneQueue
    init_args:
      size: 4
      every_n_updates: 4
      max_steps_per_scene: 10
      alpha: 1.0
      gradient_clip: 30.0
      min_progress_ratio: 0.5
  - class_path: lightning.pytorch.callbacks.ModelCheckpoint
    init_args:
      dirpath: runs/grpo/checkpoints
      filename: null
      monitor: null
      verbose: false
      save_last: true
      save_top_k: 1
      save_on_exception: false
      save_weights_only: false
      mode: min
      auto_insert_metric_name: true
      every_n_train_steps: 25
      train_time_interval: null
      every_n_epochs: null
      save_on_train_epoch_end: null
      enable_version_counter: false
  fast_dev_run: false
  max_epochs: null
  min_epochs: null
  max_steps: 100
  min_steps: null
  max_time: 00:01:00:00
  limit_train_batches: null
  limit_val_batches: null
  limit_test_batches: null
  limit_predict_batches: null
  overfit_batches: 0.0
  val_check_interval: 25
  check_val_every_n_epoch: null
  num_sanity_val_steps: 0
  log_every_n_steps: 1
  enable_checkpointing: null
  enable_progress_bar: false
  enable_model_summary: null
  accumulate_grad_batches: 1
  gradient_clip_val: null
  gradient_clip_algorithm: null
  deterministic: null
  benchmark: null
  inference_mode: true
  use_distributed_sampler: true
  profiler: null
  detect_anomaly: false
  barebones: false
  plugins: null
  sync_batchnorm: false
  reload_dataloaders_every_n_epochs: 0
  default_root_dir: null
  enable_autolog_hparams: true
  model_registry: null
model:
  class_path: roxdrive.stages.grpo.GRPOModule
  init_args:
    planner_checkpoint: /tmp/g6/final/grpo_official.ckpt
    vocabulary: null
    world_model:
      class_path: roxdrive.world_model.EmbeddedWorldModel
      init_args:
        camera: null
        chunk_frames: 12
        unfaithful_prob: 0.3
        error_kinds:
        - heading_drift
        - speed_scale
        - lateral_drift
        - lag
        - freeze
        heading_drift_deg_per_s:
        - 8.0
        - 15.0
        speed_scale_range:
        - 0.4
        - 0.7
        lateral_drift_m_per_s:
        - 0.6
        - 1.2
        lag_frames:
        - 6
        - 12
        freeze_after_frames:
        - 0
        - 6
        frame_rate: 12.0
        context_frames: 9
        seed: 0
        renderer_cache: 32
    val_world_model: null
    group_mode: sample
    group_size: 4
    steps: 4
    temperature: 1.0
    scorer_preset: nuscenes
    scorer_overrides: null
    gamma: 0.99
    a_max: 3.0
    eps: 1.0e-12
    zero_std_tol: 1.0e-06
    beta: 0.4
    lam: 0.001
    lr: 0.0003
    backbone_lr_scale: 0.1
    weight_decay: 0.01
    lr_milestones:
    - 60
    - 90
    lr_values:
    - 0.0001
    - 3.0e-05
    gradient_clip: 10.0
    val_episodes_per_scene: 4
    val_episode_stride: 48
    val_select: sample
    val_group_size: 2
    picture_every_n_updates: 25
    seed: 0
data:
  class_path: datamodules.DrivingDataModule
  init_args:
    source: synthetic
    root: data/synthetic
    task: closed_loop
    batch_size: 2
    num_workers: 0
    cameras: null
    image_height: 64
    image_width: 128
    hfov_deg: 100.0
    frame_rate: 12.0
    window_frames: 49
    history_frames: 3
    history_stride: 4
    future_frames: 36
    rollout_frames: 48
    window_stride: 6
    max_scenes: null
    scene_cache: 64
    cache_frames: false
    shuffle_scene_group: 16
    synthetic_scenes: 64
    synthetic_seed: 0
    synthetic_duration_s: 20.0
ckpt_path: null
verbose: true
weights_only: null
