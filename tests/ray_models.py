"""A world model that fails on request, for the Ray pool's fault tests: importable by the pool's actors (the test
session puts tests/ on their PYTHONPATH)."""

import os
import time

from roxdrive.world_model import EmbeddedWorldModel


class FailOnMarker(EmbeddedWorldModel):
    """The embedded model, except that the first ``generate`` to take the file ``marker`` (it removes it, so one
    actor only) ends its process if the file says ``exit`` (a crashed generator) or sleeps ``hang_s`` if it says
    ``hang`` (a hung one)."""

    def __init__(self, marker: str, hang_s: float = 60.0, **kwargs):
        super().__init__(**kwargs)
        self.marker, self.hang_s = marker, hang_s

    def generate(self, sessions, index, commanded, frames):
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
