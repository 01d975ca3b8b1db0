# The embedded synthetic driving world (generated into `root` on first use; no download).
# Combine with a stage config: python train.py fit --config avfe.yaml --config data/synthetic.yaml
data:
  class_path: roxdrive.datamodules.DrivingDataModule
  init_args:
    source: synthetic
    root: data/synthetic
    synthetic_scenes: 64
    synthetic_seed: 0
