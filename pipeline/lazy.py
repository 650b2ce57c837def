"""Package attributes imported on first use, so that building the command line (``uw360 --help``, option
errors) imports neither Warp nor SciPy."""

from __future__ import annotations

import importlib


def lazy_exports(package: str, exports: dict[str, str]):
    """A module ``__getattr__`` for ``package``: ``exports`` maps a public name to the submodule that defines
    it (relative, e.g. ``"stitcher"``), imported when the name is first read."""

    def __getattr__(name: str):
        module = exports.get(name)
        if module is None:
            raise AttributeError(f"module {package!r} has no attribute {name!r}")
        value = getattr(importlib.import_module(f"{package}.{module}"), name)
        globals_ = importlib.import_module(package).__dict__
        globals_[name] = value  # later reads skip __getattr__
        return value

    return __getattr__
