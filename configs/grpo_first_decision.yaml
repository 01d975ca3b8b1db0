# Experimental preset (ours, docs/grpo.md "The held-out benchmark and the diagnosis"): GRPO whose groups compare
# first decisions, on mined failures of the current policy, from the synthetic training stream.
#   python benchmarks/grpo_gain.py --config configs/grpo_first_decision.yaml     # -> runs/grpo_first
# Departures from configs/grpo.yaml (the paper's settings), each with the measurement that motivates it:
#   group_mode first, G 8     the 8 sessions of a window take 8 distinct first decisions, then drive greedily: their
#                             returns differ only through that decision (headroom: every greedy failure of the
#                             pretrained planner has a safe first decision in the vocabulary)
#   scene_selection greedy_failures, mined_share 0.5: of the 8 windows of an update, 4 are windows (of 64 candidates)
#                             that the current policy fails greedily, 4 plain ones that keep teaching progress
#                             (grpo_diagnosis: 22 % of sampled groups are mixed without the filter, 5 % with it;
#                             failures only: the policy slows down, DS falls)
#   advantage_scale batch     all-safe groups carry 70 % of |A| under Eq. 9's per-group std, 13 % under the batch std
#   no AVFE filter, faithful world model: at eta 0.75 the AVFE keeps 38 % of the faithful sessions (grpo_diagnosis)
#   train_stream              no training scene repeats (no overfitting to 51 training scenes)
#   lr 3e-4 constant, beta 0.05 (paper 0.4 nuScenes / 0.01 in-house), 40 updates
#   no hard-scene queue: it revises stored training scenes, and streamed scenes are not stored
# lambda and the clipping are the paper's.
model:
  class_path: roxdrive.stages.grpo.GRPOModule
  init_args:
    planner_checkpoint: runs/pretrain/checkpoints/last.ckpt
    world_model:
      class_path: roxdrive.world_model.EmbeddedWorldModel
      init_args: {chunk_frames: 12, unfaithful_prob: 0.0}
    group_mode: first
    group_size: 8
    steps: 4
    advantage_scale: batch
    scene_selection: greedy_failures
    scenes_per_update: 8
    mined_share: 0.5
    beta: 0.05
    lr: 3.0e-4
    lr_milestones: []
    lr_values: []
    val_episodes_per_scene: 16
    val_episode_stride: 12
    picture_every_n_updates: 0
data:
  class_path: datamodules.DrivingDataModule
  init_args:
    source: synthetic
    root: data/synthetic
    task: closed_loop
    batch_size: 64             # candidate windows per update, of which the greedy failures (at most 8) are rolled out
    num_workers: 0
    rollout_frames: 48
    scene_cache: 64
    train_stream: true
    stream_windows_per_scene: 2
trainer:
  accelerator: cpu
  devices: 1
  max_steps: 40
  max_time: "00:01:00:00"
  val_check_interval: 1000     # no closed-loop validation during the run: grpo_gain.py evaluates the held-out set
  check_val_every_n_epoch: null
  limit_val_batches: 0
  num_sanity_val_steps: 0
  log_every_n_steps: 1
  logger:
    class_path: lightning.pytorch.loggers.WandbLogger
    init_args: {project: roxdrive, name: grpo_first, save_dir: runs/grpo_first, offline: true}
  callbacks:
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args: {dirpath: runs/grpo_first/checkpoints, save_last: true, enable_version_counter: false,
                  every_n_train_steps: 20}
