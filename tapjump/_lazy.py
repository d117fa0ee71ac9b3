"""Lazy package exports: a package names what it offers, and a name's module loads on first use.

So ``import tapjump.tracking`` (and the command line's ``--help``) stays light: numba,
numpy and the rest load when a function that needs them is first looked up.
"""

from __future__ import annotations

import importlib


def lazy_exports(package: str, where: dict[str, str]):
    """``__getattr__`` and ``__dir__`` for a package whose exports live in submodules.

    Parameters
    ----------
    package : str
        The package's ``__name__``.
    where : dict
        Exported name -> submodule (relative to the package) that defines it; a
        name equal to its submodule's last component exports the submodule itself.
    """

    def __getattr__(name):
        if name not in where:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        module = importlib.import_module(f"{package}.{where[name]}")
        return module if where[name].rpartition(".")[2] == name else getattr(module, name)

    def __dir__():
        return sorted(set(where) | {"__doc__", "__name__", "__path__"})

    return __getattr__, __dir__
