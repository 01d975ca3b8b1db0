# Stage 1: the Action-Vision Faithfulness Evaluator (paper Sec. 4.2, Eqs. 3, 5-7,
# Algorithm 2): an inverse-dynamics Rectified-Flow velocity field over front-view windows, trained with
#   L_AVFE = L_RF + lambda_geo * m(sigma) * L_geo   (paper defaults: lambda_geo 1e-3, gate [0.2, 0.7], shift 10)
# on the embedded synthetic world (generated into data/synthetic on first use; no download).
#   python train.py fit --config configs/avfe.yaml        # ~8 min on 2 CPU cores (8m06s measured, shared cores)
#   python train.py validate --config configs/avfe.yaml --ckpt_path runs/avfe/checkpoints/last.ckpt
# Plain RF fine-tuning (the paper's baseline): add --model.init_args.lambda_geo 0
# Writes runs/avfe/checkpoints/last.ckpt (read by configs/grpo.yaml's AVFEFilter and the evaluation stage), the
# wandb offline run under runs/avfe/wandb/ (metrics val/ade_3s, val/se2_ade_3s, val/rot_mean_deg, ... and the
# val/trajectories images), see docs/avfe.md. The paper's cluster settings are in configs/nuscenes/avfe.yaml.
model:
  class_path: roxdrive.stages.avfe.AVFEModule
  init_args:                   # the objective keeps the paper defaults (lambda_geo 1e-3, gate, shift 10) ...
    horizons_s: [0.5, 1.0, 2.0, 4.0]  # ... and the paper's L_geo horizons that fit the 4 s window (6 s needs 73 frames)
    metric_horizons_s: [3.0, 4.0]  # validation ADE at 3 and 4 s, FDE at 4 s: what the 4 s window covers (paper: 3, 6)
    velocity_field:
      class_path: roxdrive.avfe.InverseDynamicsVelocityField
      init_args:
        d_model: 64            # a small velocity field: ~1,000 steps fit the CPU budget
        channels: [8, 16, 32, 64]
        motion: ground         # the pair encoder also reads metric top-down ground views (known camera): docs/avfe.md levers
    lr: 2.0e-3
    warmup_steps: 50
    cpu_threads: 1             # one core trains, the other renders in the DataLoader worker
data:
  class_path: roxdrive.datamodules.DrivingDataModule
  init_args:
    source: synthetic
    root: data/synthetic
    task: inverse_dynamics
    window_frames: 49          # 48 action tokens = 4 s at 12 Hz: L_geo horizons 0.5-4 s, metrics at 3 s
    image_height: 32           # small frames: rendering and the CNNs fit the CPU budget; the AVFE resizes
    image_width: 64            # larger frames (e.g. the world model's) to this size at inference
    batch_size: 8
    num_workers: 1
    scene_cache: 64            # every scene stays cached in the worker ...
    cache_frames: true         # ... with its rendered frames: each frame is rendered once, not once per window
    perturb_prob: 0.5          # half the training windows are rendered along policy-like perturbed paths (docs/avfe.md)
trainer:
  accelerator: cpu
  devices: 1
  max_epochs: 8                # 8 x 204 batches: the 1,632 training windows 8 times, 1,632 steps
  max_time: "00:00:14:00"      # safety stop inside the 15-minute budget
  log_every_n_steps: 10
  logger:
    class_path: lightning.pytorch.loggers.WandbLogger
    init_args: {project: roxdrive, name: avfe, save_dir: runs/avfe, offline: true}
  callbacks:
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args: {dirpath: runs/avfe/checkpoints, save_last: true, enable_version_counter: false, save_top_k: 0}  # last.ckpt only
    - class_path: lightning.pytorch.callbacks.LearningRateMonitor
      init_args: {logging_interval: step}
