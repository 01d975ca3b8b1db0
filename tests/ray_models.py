"""A world model that fails on request and writes its sessions' state, for the Ray pool's tests: importable by the
pool's actors (the test session puts tests/ on their PYTHONPATH)."""

import os
import time

import torch

from roxdrive.world_model import EmbeddedWorldModel


class FailOnMarker(EmbeddedWorldModel):
    """The embedded model, except that the first ``generate`` to take the file ``marker`` (it removes it, so one
    actor only) ends its process if the file says ``exit`` (a crashed generator) or sleeps ``hang_s`` if it says
    ``hang`` (a hung one); and ``generate`` writes ``state["generated"][index]`` = the chunk it generates (1, 2,
    ...: at the slot of ``steps_taken``, as the docs' adapters keep their state)."""

    def __init__(self, marker: str, hang_s: float = 60.0, **kwargs):
        super().__init__(**kwargs)
        self.marker, self.hang_s = marker, hang_s

    def init_state(self, sessions):
        return {**super().init_state(sessions), "generated": torch.zeros(len(sessions), dtype=torch.long)}

    def generate(self, sessions, index, commanded, frames):
        sessions.state["generated"][index] = sessions.steps_taken[index] + 1
        try:
            with open(self.marker) as f:
                fault = f.read().strip()
            os.remove(self.marker)
        except FileNotFoundError:
            return super().generate(sessions, index, commanded, frames)
        if fault == "exit":
            os._exit(1)
        time.sleep(self.hang_s)
        return super().generate(sessions, index, commanded, frames)
