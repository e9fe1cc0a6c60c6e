"""Opening demonstration hdf5 files and reading their datasets with errors that say where."""

from __future__ import annotations

from pathlib import Path

import h5py
import numpy as np

from tvirl.data.contract import DataValidationError
from tvirl.data.readers.common import sorted_names


def open_hdf5(path: Path) -> h5py.File:
    """Open ``path`` read-only; a missing, truncated or corrupt file raises a clear error."""
    if not path.is_file():
        raise DataValidationError(f"{path}: no such file; expected an hdf5 demonstration file")
    try:
        return h5py.File(path, "r")
    except OSError as err:
        raise DataValidationError(f"{path}: cannot open as hdf5 (truncated or corrupt file?): {err}") from err


def demo_names(f: h5py.File, where: str) -> list[str]:
    """The ``data/demo_<k>`` group names in numeric order (``demo_2`` before ``demo_10``)."""
    if "data" not in f or not isinstance(f["data"], h5py.Group):
        raise DataValidationError(f"{where}: no 'data' group; expected data/demo_<k> groups")
    names = [k for k in f["data"].keys() if k.startswith("demo_")]
    if not names:
        raise DataValidationError(f"{where}: 'data' holds no demo_<k> groups")
    return sorted_names(names)


def read_array(group: h5py.Group, key: str, where: str, ndim: int | None = None) -> np.ndarray:
    """Read dataset ``key`` of ``group``; missing, unreadable or non-finite data names the field."""
    if key not in group:
        raise DataValidationError(f"{where}: missing dataset '{key}'; found {sorted(group.keys())}")
    try:
        value = np.asarray(group[key][()])
    except (OSError, TypeError, ValueError) as err:
        raise DataValidationError(f"{where}: dataset '{key}' cannot be read: {err}") from err
    if ndim is not None and value.ndim != ndim:
        raise DataValidationError(
            f"{where}: dataset '{key}' has shape {value.shape}; expected {ndim} dimensions"
        )
    if value.dtype.kind == "f" and not np.all(np.isfinite(value)):
        bad = tuple(int(i) for i in np.argwhere(~np.isfinite(value))[0])
        raise DataValidationError(
            f"{where}: dataset '{key}' has a non-finite value (NaN or inf) at index {bad}"
        )
    return value


def attr_str(obj: h5py.HLObject, key: str, default: str | None = None) -> str | None:
    """A string attribute (bytes decoded), or ``default`` when absent."""
    if key not in obj.attrs:
        return default
    value = obj.attrs[key]
    if isinstance(value, bytes):
        return value.decode("utf-8")
    if isinstance(value, np.ndarray) and value.shape == ():
        value = value.item()
    return value if isinstance(value, str) else str(value)
