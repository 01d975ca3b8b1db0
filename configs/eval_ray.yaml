# Closed-loop evaluation (configs/eval.yaml: the development set's 600 episodes, greedy, paired with the pretrained
# planner) with the world model served by a local pool of 2 Ray actors (docs/world_model.md, "Scaling out"); the same table as configs/eval.yaml. Needs the ray
# extra (pip install -e ".[ray]"):
#   python train.py test --config configs/eval_ray.yaml
# An existing Ray cluster: --model.init_args.world_model.init_args.address auto (or ray://head:10001). The
# world model is the one the evaluation stage builds by default (the data's 64x128 front camera, 12 frames per step,
# only the planner's frames drawn), as its class_path / init_args.
model:
  class_path: roxdrive.stages.evaluation.ClosedLoopEvalModule
  init_args:
    planner: runs/grpo/checkpoints/last.ckpt
    reference: runs/pretrain/checkpoints/last.ckpt
    preset: embedded
    episodes_per_scene: 3
    episode_stride: 90
    world_model:
      class_path: roxdrive.ray_world_model.RayWorldModel
      init_args:
        class_path: roxdrive.world_model.EmbeddedWorldModel
        init_args: {chunk_frames: 12, unfaithful_prob: 0.0, seed: 0, observed_history: [3, 4]}
        num_actors: 2
        num_cpus: 1.0
data:
  class_path: roxdrive.datamodules.DrivingDataModule
  init_args:
    source: synthetic
    root: data/eval_dev
    synthetic_seed: 1
    synthetic_scenes: 200
    synthetic_split_fractions: [0.0, 0.0, 1.0]
    task: closed_loop
    batch_size: 8
    num_workers: 0
    rollout_frames: 48
trainer:
  accelerator: cpu
  devices: 1
  logger:
    class_path: lightning.pytorch.loggers.WandbLogger
    init_args: {project: roxdrive, name: eval_ray, save_dir: runs/eval_ray, offline: true}
