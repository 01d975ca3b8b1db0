"""World models that fail on request, for the Ray pool's fault tests: importable by the pool's actors (the test
session puts tests/ on their PYTHONPATH)."""

import os
import time

from roxdrive.world_model import EmbeddedWorldModel


class FailOnMarker(EmbeddedWorldModel):
    """The embedded model, except that the first ``generate`` to find the file ``marker`` (and remove it: one actor
    only) ends its process (``fault: exit``, a crashed generator) or sleeps ``hang_s`` (``fault: hang``)."""

    def __init__(self, marker: str, fault: str = "exit", hang_s: float = 60.0, **kwargs):
        super().__init__(**kwargs)
        if fault not in ("exit", "hang"):
            raise ValueError(f"fault={fault!r}: choose exit or hang")
        self.marker, self.fault, self.hang_s = marker, fault, hang_s

    def generate(self, sessions, index, commanded, frames):
        try:
            os.remove(self.marker)
        except FileNotFoundError:
            return super().generate(sessions, index, commanded, frames)
        if self.fault == "exit":
            os._exit(1)
        time.sleep(self.hang_s)
        return super().generate(sessions, index, commanded, frames)
