"""Deprecated: the old top-level name of ``roxdrive.datamodules`` (``roxdrive.deprecated_paths``)."""

from roxdrive.deprecated_paths import redirect

redirect(__name__, "roxdrive.datamodules")
