# Stage 2 (GRPO) with the training world model served by a local pool of 2 Ray actors (docs/world_model.md,
# "Scaling out"): configs/grpo.yaml's recipe, a config change alone. Needs the ray extra (pip install -e ".[ray]"):
#   python train.py fit --config configs/grpo_ray.yaml                 # -> runs/grpo_ray/checkpoints/last.ckpt
# A short run (6 updates, then the closed-loop validation) that shows the pool at work; --trainer.max_steps 60
# --trainer.val_check_interval 60 is configs/grpo.yaml's whole recipe, with the same rollouts (tests/
# test_ray_world_model.py checks that a pool gives the in-process records). To join an existing Ray cluster
# instead of starting a local one: --model.init_args.world_model.init_args.address auto (or ray://head:10001).
# A GPU world model: its class_path / init_args (device: cuda), num_gpus: 1 and num_cpus per actor.
# Differences from configs/grpo.yaml: stream_renderers false (the loader's renderers would be drawn in this
# process, while the actors build their own); the validation's world model stays in-process (it could be a
# RayWorldModel the same way).
model:
  class_path: roxdrive.stages.grpo.GRPOModule
  init_args:
    planner_checkpoint: runs/pretrain/checkpoints/last.ckpt
    world_model:
      class_path: roxdrive.ray_world_model.RayWorldModel
      init_args:
        class_path: roxdrive.world_model.EmbeddedWorldModel
        init_args: {chunk_frames: 12, unfaithful_prob: 0.0, observed_history: [3, 4]}
        num_actors: 2
        num_cpus: 1.0
        num_gpus: 0.0
        step_timeout_s: 600.0
        max_restarts: 3
    group:
      mode: first
      size: 8
      temperature: 0.5
      steps: 4
    advantage:
      scale: batch
    selection:
      scenes: greedy_failures
      scenes_per_update: 8
      mined_share: 0.5
    regularisation:
      beta: 0.05
    optimisation:
      lr: 3.0e-4
      backbone_lr_scale: 1.0
      lr_milestones: []
      lr_values: []
    validation:
      episodes_per_scene: 16
      episode_stride: 12
    picture_every_n_updates: 0
data:
  class_path: roxdrive.datamodules.DrivingDataModule
  init_args:
    source: synthetic
    root: data/synthetic
    task: closed_loop
    batch_size: 64
    num_workers: 1
    rollout_frames: 48
    scene_cache: 64
    train_stream: true
    stream_windows_per_scene: 2
    stream_renderers: false
trainer:
  accelerator: cpu
  devices: 1
  max_steps: 6
  max_time: "00:01:00:00"
  val_check_interval: 6
  check_val_every_n_epoch: null
  num_sanity_val_steps: 0
  log_every_n_steps: 1
  logger:
    class_path: lightning.pytorch.loggers.WandbLogger
    init_args: {project: roxdrive, name: grpo_ray, save_dir: runs/grpo_ray, offline: true}
  callbacks:
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args: {dirpath: runs/grpo_ray/checkpoints, save_last: true, enable_version_counter: false,
                  save_top_k: -1, every_n_train_steps: 6}
