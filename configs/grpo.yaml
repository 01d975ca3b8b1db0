# Stage 2: scene-level closed-loop GRPO (paper Sec. 4.3, Eqs. 8-13, Algorithm 1) on the embedded synthetic world,
# the configuration that lowers held-out failures (docs/grpo.md "What makes GRPO work here"). After the pretrain and
# AVFE stages:
#   python train.py fit --config configs/grpo.yaml                       # -> runs/grpo/checkpoints/last.ckpt
#   python benchmarks/grpo_gain.py                                       # the same run, then the held-out table
#   python train.py test --config configs/eval.yaml --model.init_args.planner runs/grpo/checkpoints/last.ckpt
# The paper's settings are configs/grpo_paper.yaml (AVFE filter, hard-scene queue, sampled groups, G 4); every
# departure below is a row of docs/grpo.md's departures table, with the measurement that justifies it:
#   group.mode first, size 8  the 8 sessions of a window take 8 distinct first decisions, then drive greedily, so
#                             their returns differ only through that decision (headroom: every greedy failure of
#                             the pretrained planner has a safe first decision in the vocabulary)
#   group.temperature 0.5     the 8 first decisions are drawn from softmax(z / 0.5): plausible alternatives to
#                             the greedy choice rather than anchors the policy never takes
#   selection greedy_failures, mined_share 0.5: of the 8 windows of an update, 4 are windows (of 64
#                             candidates) that the current policy fails greedily, 4 plain ones that keep teaching
#                             progress
#   advantage.scale batch     all-safe groups carry 70 % of |A| under Eq. 9's per-group std, 13 % under the batch std
#   optimisation.backbone_lr_scale 1.0: the image encoder learns at the heads' lr (paper 0.1): the pretrained features do
#                             not separate the windows that fail, so RL at 0.1x only moved the logits
#   no AVFE filter, faithful world model: the unfaithful sessions of the embedded model leave 98-100 % of the trained
#                             decisions' advantage signs unchanged, and neither the AVFE (59 % of faithful kept) nor the
#                             oracle filter lowered failures (docs/grpo.md, "Groups at policy-induced states")
#   train_stream              no training scene repeats (no overfitting to 51 training scenes)
#   optimisation.lr 3e-4 constant, regularisation.beta 0.05 (paper 0.4 nuScenes / 0.01 in-house)
#   no hard-scene queue: not measured with the stream (a streamed hard scene is now revised from its id)
# lambda, gamma and the clipping are the paper's.
model:
  class_path: roxdrive.stages.grpo.GRPOModule
  init_args:
    planner_checkpoint: runs/pretrain/checkpoints/last.ckpt
    world_model:
      class_path: roxdrive.world_model.EmbeddedWorldModel
      init_args: {chunk_frames: 12, unfaithful_prob: 0.0,
                  observed_history: [3, 4]}  # draws only the planner's frames (3 of 12): no AVFE filter reads the rest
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
    batch_size: 64             # candidate windows per update: up to 4 greedy failures and 4 others are rolled out
    num_workers: 1             # one loader worker generates the stream's scenes and builds their renderers ...
    rollout_frames: 48
    scene_cache: 64
    train_stream: true
    stream_windows_per_scene: 2
    stream_renderers: true     # ... on the second core, while the step runs on the first (the same frames)
trainer:
  accelerator: cpu
  devices: 1
  max_steps: 60
  max_time: "00:01:00:00"
  val_check_interval: 60       # one closed-loop validation (96 episodes), after the last update; grpo_gain.py
  check_val_every_n_epoch: null  # evaluates the 600 development-set episodes (configs/eval.yaml)
  num_sanity_val_steps: 0
  log_every_n_steps: 1
  logger:
    class_path: lightning.pytorch.loggers.WandbLogger
    init_args: {project: roxdrive, name: grpo, save_dir: runs/grpo, offline: true}
  callbacks:
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args: {dirpath: runs/grpo/checkpoints, save_last: true, enable_version_counter: false,
                  save_top_k: -1, every_n_train_steps: 20}
