# Stage 0 for a VLA planner on an in-house dataset in the canonical scene format (docs/scenes.md), cluster settings
# (paper App. F, in-house paragraph, and Table 4, the in-house VLAs): the VLA gets an anchor-selection head over
# RAD's 3,394 anchors and an offset regression head (roxdrive.vla.VLAPlanner, docs/planner.md "VLA planners") and
# is trained open-loop, 20K iterations at batch 32.
# Download the checkpoint first (one of the paper's three; any local directory with the model, its tokenizer and
# its image processor works), point model_name_or_path at it, then on a GPU node:
#   pip install -e ".[vla]"
#   hf download Qwen/Qwen3-VL-2B-Instruct --local-dir models/Qwen3-VL-2B-Instruct   # or Qwen/Qwen2.5-VL-3B-Instruct,
#                                                                                   # google/gemma-3-4b-it
#   python train.py fit --config configs/inhouse/pretrain_vla.yaml
# then configs/inhouse/grpo_vla.yaml. 8 GPUs x batch 4 = global batch 32; 20,000 optimizer steps.
model:
  class_path: roxdrive.stages.pretrain.PlannerPretrainModule
  init_args:
    planner:
      class_path: roxdrive.vla.VLAPlanner
      init_args:
        model_name_or_path: models/Qwen3-VL-2B-Instruct   # placeholder: the downloaded checkpoint's directory
        num_anchors: 3394      # RAD's vocabulary size, checked against the vocabulary file
        horizon: 36            # = data future_frames (3 s at 12 Hz)
        history_frames: 3      # = data history_frames
        cameras: 1             # = len(data cameras)
        pooling: last          # the last prompt token's hidden state feeds the heads
        fine_tuning: full      # full | lora | frozen (docs/planner.md: memory per GPU)
        gradient_checkpointing: true
        bf16_autocast: true
    vocabulary: runs/inhouse/pretrain/vocabulary.npz   # K = 3394, shared with configs/inhouse/grpo*.yaml
    lr: 1.0e-4
    backbone_lr_scale: 0.1     # the pretrained backbone at 0.1x the new heads' rate, as in the RL stage
    weight_decay: 0.01
data:
  class_path: roxdrive.datamodules.DrivingDataModule
  init_args:
    source: scenes
    root: data/inhouse
    task: imitation
    image_height: 256
    image_width: 512
    future_frames: 36
    batch_size: 4              # per GPU
    num_workers: 4
    scene_cache: 32
trainer:
  accelerator: gpu
  devices: 8
  strategy: ddp
  max_steps: 20000
  max_epochs: -1
  val_check_interval: 2000
  check_val_every_n_epoch: null
  gradient_clip_val: 1.0
  log_every_n_steps: 50
  logger:
    class_path: lightning.pytorch.loggers.WandbLogger
    init_args: {project: roxdrive, name: inhouse-pretrain-vla, save_dir: runs/inhouse/pretrain_vla, offline: true}
  callbacks:
    - class_path: lightning.pytorch.callbacks.ModelCheckpoint
      init_args: {dirpath: runs/inhouse/pretrain_vla/checkpoints, save_last: true, enable_version_counter: false,
                  every_n_train_steps: 2000}     # no monitor: last.ckpt always holds the latest weights
    - class_path: lightning.pytorch.callbacks.LearningRateMonitor
      init_args: {logging_interval: step}
