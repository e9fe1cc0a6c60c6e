"""Registry of data sources: a name (``data=<name>`` in the recipes) to a reader function.

A reader takes keyword parameters (``path`` and its own options, e.g. ``strict``) and
returns a :class:`~tvirl.data.contract.SourceData`. Readers register themselves with
:func:`register_source`; :func:`read_source` looks one up and calls it.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable

from tvirl.data.contract import SourceData

Reader = Callable[..., SourceData]

_READERS: dict[str, Reader] = {}
# Modules whose import registers readers; imported lazily so that `tvirl.data` stays light.
_READER_MODULES = ("tvirl.data.synthetic", "tvirl.data.readers")


class UnknownDatasetError(KeyError):
    """Raised for a dataset/source name that no reader registered."""

    def __str__(self) -> str:  # KeyError quotes its message; keep it readable
        return str(self.args[0])


def register_source(name: str) -> Callable[[Reader], Reader]:
    """Decorator: register ``fn`` as the reader of source ``name``."""

    def decorator(fn: Reader) -> Reader:
        _READERS[name] = fn
        return fn

    return decorator


def _import_readers() -> None:
    for module in _READER_MODULES:
        try:
            importlib.import_module(module)
        except ModuleNotFoundError as err:
            if err.name != module:
                raise


def available_sources() -> list[str]:
    """Names of every registered source."""
    _import_readers()
    return sorted(_READERS)


def read_source(name: str, **params) -> SourceData:
    """Read source ``name`` with its parameters (``path``, ``strict``, reader options)."""
    _import_readers()
    if name not in _READERS:
        raise UnknownDatasetError(
            f"unknown dataset source '{name}'; expected one of {sorted(_READERS)}"
        )
    return _READERS[name](**params)
