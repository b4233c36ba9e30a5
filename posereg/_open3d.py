"""The one place that imports Open3D, on first use.

Open3D's Linux wheels link against ``libusb-1.0.so.0``, which bare machines lack. The
``libusb-package`` wheel ships that library; loading it globally before ``import open3d``
satisfies the dynamic linker without a system install.

``o3d`` is a stand-in that imports Open3D (slow: it pulls in its plotting stack) the first time an
attribute is asked of it, so commands that never touch a point cloud (``--help``, ``evaluate`` without
VSD renders, reading results) do not pay for it.
"""

from __future__ import annotations

import ctypes
import os
from types import ModuleType
from typing import Any


def _load() -> ModuleType:
    try:  # pragma: no cover - depends on the machine
        import libusb_package

        path = libusb_package.get_library_path()
        if path is not None and os.path.exists(str(path)):
            ctypes.CDLL(str(path), mode=ctypes.RTLD_GLOBAL)
    except ImportError:  # a system libusb may still be present
        pass
    import open3d

    open3d.utility.set_verbosity_level(open3d.utility.VerbosityLevel.Error)
    return open3d


class _Open3D:
    """Forwards every attribute to the open3d module, importing it on the first one."""

    _module: ModuleType | None = None

    def __getattr__(self, name: str) -> Any:
        if _Open3D._module is None:
            _Open3D._module = _load()
        return getattr(_Open3D._module, name)


o3d: Any = _Open3D()

__all__ = ["o3d"]
