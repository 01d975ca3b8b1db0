"""Lightning callbacks, installed as ``roxdrive.callbacks``: the GRPO stage's AVFE rollout filter (and its oracle
upper bound) and hard-scene queue (their rules live in ``roxdrive.faithfulness`` and ``roxdrive.grpo``), and the
timing summary and run summary every stage gets."""

from roxdrive.deprecated_paths import redirect

redirect(__name__, "roxdrive.callbacks")  # imported as ``callbacks`` (the repository root on sys.path): the old name

from roxdrive.callbacks.avfe_filter import AVFEFilter, OracleFilter  # noqa: E402
from roxdrive.callbacks.hard_scene_queue import HardScene, HardSceneQueue  # noqa: E402
from roxdrive.callbacks.run_summary import RunSummary  # noqa: E402
from roxdrive.callbacks.timing import StageTimer  # noqa: E402

__all__ = ["AVFEFilter", "OracleFilter", "HardScene", "HardSceneQueue", "RunSummary", "StageTimer"]
