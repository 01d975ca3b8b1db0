"""The pre-0.2 top-level import paths ``callbacks`` and ``datamodules``, kept for one release: importing one warns
(``DeprecationWarning``) and gives the very module of its new name, ``roxdrive.callbacks`` / ``roxdrive.datamodules``
(one module, so one class: ``callbacks.AVFEFilter is roxdrive.callbacks.AVFEFilter``), its submodules too."""

from __future__ import annotations

import importlib
import importlib.abc
import importlib.util
import sys
import warnings
from types import ModuleType

#: old top-level name -> the package's name for the same folder.
RENAMED = {"callbacks": "roxdrive.callbacks", "datamodules": "roxdrive.datamodules"}


class _Alias(importlib.abc.MetaPathFinder, importlib.abc.Loader):
    """Resolves ``<old>.<sub>`` to the already-importable ``<new>.<sub>`` (the import returns that module)."""

    def __init__(self, old: str, new: str):
        self.old, self.new = old, new

    def find_spec(self, fullname: str, path=None, target=None):
        if not fullname.startswith(self.old + "."):
            return None
        return importlib.util.spec_from_loader(fullname, self)

    def create_module(self, spec) -> ModuleType:
        return ModuleType(spec.name)  # a placeholder: exec_module puts the real module in its place

    def exec_module(self, module: ModuleType) -> None:
        sys.modules[module.__name__] = importlib.import_module(self.new + module.__name__[len(self.old):])


def redirect(name: str, new: str) -> None:
    """Called by a module imported as ``name``: when that is the old name of ``new``, warn and make ``name`` (and its
    submodules) the module ``new``; under its own name, nothing."""
    if name == new:
        return
    if RENAMED.get(name) != new:
        raise ImportError(f"{name!r} is not an old name of {new!r} (the renamed packages: {RENAMED})")
    warnings.warn(f"`{name}` is deprecated: import `{new}` (the old name is removed in the next release)",
                  DeprecationWarning, stacklevel=3)
    sys.modules[name] = importlib.import_module(new)
    if not any(isinstance(f, _Alias) and f.old == name for f in sys.meta_path):
        sys.meta_path.insert(0, _Alias(name, new))
