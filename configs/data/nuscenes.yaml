# nuScenes converted into canonical scenes (run the converter first, see docs/nuscenes.md):
#   python -m roxdrive.scenes convert-nuscenes --dataroot /data/nuscenes --version v1.0-trainval --out data/nuscenes_canonical
# Combine with a stage config: python train.py fit --config avfe.yaml --config data/nuscenes.yaml
data:
  class_path: roxdrive.datamodules.DrivingDataModule
  init_args:
    source: nuscenes
    root: data/nuscenes_canonical
    cameras: [CAM_FRONT]
