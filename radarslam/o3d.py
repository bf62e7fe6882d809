"""Import open3d, preloading the libusb that its wheels need on machines that lack it."""

from __future__ import annotations

import ctypes
import importlib


def import_open3d():
    """Return the ``open3d`` module.

    The open3d wheels link against ``libusb-1.0.so.0``; a fresh machine has none. Only when the
    plain import fails for that reason, the copy shipped by the ``libusb-package`` wheel is loaded
    globally with ctypes and the import retried.
    """
    try:
        return importlib.import_module("open3d")
    except ImportError as exc:
        if "libusb" not in str(exc):
            raise
    import libusb_package

    ctypes.CDLL(str(libusb_package.get_library_path()), mode=ctypes.RTLD_GLOBAL)
    return importlib.import_module("open3d")
