"""The platform's control plane, and a superset of the standard-library ``platform`` module.

The user's command is ``python -m platform.submit``, so this package shadows the stdlib module of
the same name that torch, ray, numpy and pytest import. To stay harmless it loads the stdlib
``platform.py`` from the stdlib directory *under the module name ``platform``* (so its classes keep
``__module__ == "platform"`` and pickle into processes that have the real stdlib module) and
re-exports every attribute of it. See docs/ARCHITECTURE.md (the platform name trap).

Nothing that runs on a Ray worker may live in or import from ``platform.*``: workers boot with the
stdlib module and cannot see this package.
"""

from __future__ import annotations

import importlib.util as _importlib_util
import sysconfig as _sysconfig
from pathlib import Path as _Path


def _load_stdlib_platform():  # noqa: ANN202 - returns a module
    path = _Path(_sysconfig.get_paths()["stdlib"]) / "platform.py"
    spec = _importlib_util.spec_from_file_location("platform", path)
    if spec is None or spec.loader is None:  # pragma: no cover - broken Python installation
        raise ImportError(f"cannot load the standard-library platform module from {path}")
    module = _importlib_util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


_stdlib = _load_stdlib_platform()
for _name in dir(_stdlib):
    if not (_name.startswith("__") and _name.endswith("__")):
        globals()[_name] = getattr(_stdlib, _name)
# The stdlib's classes (uname_result, ...) say __module__ == "platform": with the re-export above
# pickle finds them here as well as in a process that has the real stdlib module.
STDLIB_PLATFORM_FILE = _stdlib.__file__
del _name
