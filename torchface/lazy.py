"""Public names that load on first use: the one mechanism behind ``torchface`` and
``torchface.video`` (``import torchface`` stays fast and pulls in OpenCV or matplotlib only
when a name that needs them is used)."""

from __future__ import annotations

import importlib
import sys
from collections.abc import Callable, Iterable, Mapping

__all__ = ["lazy_exports"]


def lazy_exports(package: str, exports: Mapping[str, str], extra: Iterable[str] = ()
                 ) -> tuple[list[str], Callable[[str], object], Callable[[], list[str]]]:
    """``(__all__, __getattr__, __dir__)`` for ``package``, whose public names are ``exports``
    (name -> module that defines it) plus ``extra`` (defined in the package itself).

    A name is imported from its module on first access and then kept on the package, so the
    next access is a plain attribute.

    Example:
        >>> all_, getattr_, _ = lazy_exports("torchface", {"load_rig": "torchface.io.rigs"})
        >>> all_, getattr_("load_rig").__name__
        (['load_rig'], 'load_rig')
    """
    names = sorted(exports) + list(extra)

    def __getattr__(name: str):
        module = exports.get(name)
        if module is None:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        value = getattr(importlib.import_module(module), name)
        setattr(sys.modules[package], name, value)
        return value

    def __dir__():
        return names

    return names, __getattr__, __dir__
