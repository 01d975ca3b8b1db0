"""Deprecated: the old top-level name of ``roxdrive.callbacks`` (``roxdrive.deprecated_paths``)."""

from roxdrive.deprecated_paths import redirect

redirect(__name__, "roxdrive.callbacks")
