"""MJX's notice that the optional NVIDIA Warp backend is absent, silenced.

Importing ``mujoco.mjx`` imports ``mujoco.mjx.warp``, which ``print``s ``Failed to import warp:
No module named 'warp'`` and ``Failed to import mujoco_warp: ...`` on every start when Warp is
not installed (this package never uses Warp: it runs MJX's JAX implementation). ``install()``
puts a one-shot import hook in front of that module: it runs the module's code with its
standard output captured and prints back every line except those two notices about a missing
module. Anything else the module prints (another failure, a warning) still appears, and the
``warnings`` and ``logging`` machinery is untouched.
"""

from __future__ import annotations

import contextlib
import importlib.abc
import importlib.machinery
import io
import re
import sys

__all__ = ["filter_notice", "install"]

_MODULE = "mujoco.mjx.warp"
_NOTICE = re.compile(r"^Failed to import (warp|mujoco_warp): No module named '(warp|mujoco_warp)")


def filter_notice(text: str) -> str:
    """``text`` without the lines that announce a missing Warp (``_NOTICE``)."""
    return "".join(line for line in text.splitlines(True) if not _NOTICE.match(line))


class _QuietLoader(importlib.abc.Loader):
    def __init__(self, loader):
        self.loader = loader

    def create_module(self, spec):
        return self.loader.create_module(spec)

    def exec_module(self, module):
        buf = io.StringIO()
        try:
            with contextlib.redirect_stdout(buf):
                self.loader.exec_module(module)
        finally:
            sys.stdout.write(filter_notice(buf.getvalue()))

    def __getattr__(self, name):  # resource readers etc. of the real loader
        return getattr(self.loader, name)


class _Finder(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path, target=None):
        if name != _MODULE:
            return None
        with contextlib.suppress(ValueError):
            sys.meta_path.remove(self)  # one module, once
        spec = importlib.machinery.PathFinder.find_spec(name, path)
        if spec is not None and spec.loader is not None:
            spec.loader = _QuietLoader(spec.loader)
        return spec


def install() -> None:
    """Silence the notice of the next import of ``mujoco.mjx.warp`` (no-op once imported)."""
    if _MODULE in sys.modules or any(isinstance(f, _Finder) for f in sys.meta_path):
        return
    sys.meta_path.insert(0, _Finder())
