# Shared trainer preset: CPU, wandb offline (set WANDB_MODE=online and `wandb login` to sync).
trainer:
  accelerator: cpu
  devices: 1
  logger:
    class_path: lightning.pytorch.loggers.WandbLogger
    init_args:
      project: roxdrive
      offline: true
