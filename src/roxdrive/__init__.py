"""RoXDrive: closed-loop RL post-training of end-to-end driving planners on world-model rollouts.

Shape legend, used in every docstring and reshaping comment of the project:

    B  scenes in a batch            G  world-model sessions (rollouts) per scene
    S  sessions in a flat batch (S = B * G)
    L  decision steps of a rollout  n  points per action (trajectory) at 12 Hz
    K  candidates (vocabulary size) T  frames
    A  agents in a scene            C  cameras;  H, W  image height and width

Frames: "global" is the scene's world frame (metres, z up); "ego" is the vehicle frame at a given
time (x forward, y left, z up). Yaw is counter-clockwise from +x, wrapped to [-pi, pi).
"""

__version__ = "0.1.0"
