# Stage 2 with the paper's settings (Sec. 4.3, Eqs. 8-13, Algorithms 1-2) on the embedded synthetic world: sampled
# groups of G 4, AVFE filtering at eta 0.75, the hard-scene queue, beta 0.4. After the pretrain and AVFE stages:
#   python train.py fit --config configs/grpo_paper.yaml                 # ~15 min on 2 CPU cores -> runs/grpo_paper
#   python benchmarks/grpo_gain.py --config configs/grpo_paper.yaml      # the same run, then the held-out table
# On the held-out benchmark this configuration does not lower failures (docs/grpo.md, departures table, first
# row); configs/grpo.yaml is the one that does. The embedded world model renders each session's frames with an
# action-following error in 30 % of the sessions, so the AVFEFilter has unfaithful rollouts to drop; drop the
# AVFEFilter entry for the paper's "RL w. All Rollouts" ablation. The paper's cluster settings are
# configs/nuscenes/grpo.yaml and configs/inhouse/grpo.yaml.
model:
  class_path: roxdrive.stages.grpo.GRPOModule
  init_args:
    planner_checkpoint: runs/pretrain/checkpoints/last.ckpt
    world_model:
      class_path: roxdrive.world_model.EmbeddedWorldModel
      init_args:
        chunk_frames: 12        # 4 decision steps x 12 frames = 4 s (the embedded preset of configs/eval.yaml)
        unfaithful_prob: 0.3    # camera: the default 64 x 128 (= the data's; setup checks they agree)
    group:
      mode: sample
      size: 4              # G sessions per scene (the in-house setting)
      steps: 4
    optimisation:
      lr: 1.0e-4                 # the paper's base lr; its decay points (50, 100) are moved to the end of this
      lr_milestones: [150, 180]  # 200-update run (a larger lr made the policy worse on held-out scenes: docs/grpo.md)
      lr_values: [3.0e-5, 1.0e-5]
    validation:
      episodes_per_scene: 16 # 16 x 6 validation scenes = 96 greedy closed-loop episodes per validation
      episode_stride: 12
    picture_every_n_updates: 25
data:
  class_path: roxdrive.datamodules.DrivingDataModule
  init_args:
    source: synthetic
    root: data/synthetic
    task: closed_loop
    batch_size: 8              # scenes per update (paper: 4 nuScenes, 10 in-house)
    num_workers: 0             # the rollout, not the loader, is the cost
    rollout_frames: 48
    scene_cache: 64
trainer:
  accelerator: cpu
  devices: 1
  max_steps: 200               # RL updates (one optimizer step each, revision updates included)
  max_time: "00:01:00:00"      # safety stop
  val_check_interval: 50       # closed-loop validation every 50 updates
  check_val_every_n_epoch: null
  num_sanity_val_steps: 0
  log_every_n_steps: 1
  logger:
    class_path: lightning.pytorch.loggers.WandbLogger
    init_args: {project: roxdrive, name: grpo_paper, save_dir: runs/grpo_paper, offline: true}
  callbacks:
    - class_path: roxdrive.callbacks.AVFEFilter
      init_args: {checkpoint: runs/avfe/checkpoints/last.ckpt, eta: 0.75}
    - class_path: roxdrive.callbacks.HardSceneQueue
      init_args: {size: 4, every_n_updates: 4, max_steps_per_scene: 10, alpha: 1.0, gradient_clip: 30.0}
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args: {dirpath: runs/grpo_paper/checkpoints, save_last: true, enable_version_counter: false, every_n_train_steps: 50}
