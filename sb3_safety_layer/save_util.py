"""
The one-file format of a safety-signal model: weights, the constructor arguments and the calibrated margin, in a
torch zip archive that ``torch.load(weights_only=True)`` reads without unpickling arbitrary objects. It reads and
writes a plain dict; :meth:`SafetySignalModel.save <sb3_safety_layer.model.SafetySignalModel.save>` and ``load``
turn a model into one and back.
"""

from __future__ import annotations

import pickle
import time
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import torch as th
from gymnasium import spaces

from sb3_safety_layer.version import __version__

FILE_FORMAT = "sb3-safety-layer/safety-signal-model"
FILE_FORMAT_VERSION = 1


def space_to_dict(space: spaces.Box) -> dict[str, Any]:
    """
    >>> space_to_dict(spaces.Box(-1.0, 1.0, (2,)))
    {'shape': [2], 'low': [-1.0, -1.0], 'high': [1.0, 1.0], 'dtype': 'float32'}

    :param space: a Box space
    :return: it as plain types
    """
    return {"shape": list(space.shape), "low": space.low.tolist(), "high": space.high.tolist(), "dtype": str(space.dtype)}


def space_from_dict(data: dict[str, Any]) -> spaces.Box:
    """
    :param data: what :func:`space_to_dict` wrote
    :return: the Box space
    """
    shape = tuple(data["shape"])
    dtype = np.dtype(data["dtype"])
    low = np.asarray(data["low"], dtype=dtype).reshape(shape)
    high = np.asarray(data["high"], dtype=dtype).reshape(shape)
    return spaces.Box(low, high, shape, dtype)  # type: ignore[arg-type]


def write_model_file(
    path: str | Path, metadata: dict[str, Any], state_dict: dict[str, th.Tensor], extra: dict[str, Any] | None = None
) -> None:
    """
    Write a model's plain dict to one file, atomically (a temporary file renamed into place).

    >>> import tempfile
    >>> path = Path(tempfile.mkdtemp()) / "model.pt"
    >>> write_model_file(path, {"num_constraints": 2}, {"w": th.zeros(3)}, extra={"note": "test"})
    >>> payload = read_model_file(path)
    >>> payload["metadata"], payload["extra"], payload["state_dict"]["w"].shape
    ({'num_constraints': 2}, {'note': 'test'}, torch.Size([3]))

    :param path: the file to write (parent folders are created)
    :param metadata: the constructor arguments and the calibrated margin, as plain types
    :param state_dict: the weights
    :param extra: more metadata of plain types (str, int, float, bool, lists and dicts of them)
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {
        "format": FILE_FORMAT,
        "format_version": FILE_FORMAT_VERSION,
        "package_version": __version__,
        "metadata": metadata,
        "extra": extra or {},
        "state_dict": {k: v.detach().cpu().clone() for k, v in state_dict.items()},
    }
    tmp = path.with_name(f".{path.name}.{time.monotonic_ns()}.tmp")
    th.save(payload, tmp)
    tmp.replace(path)


def read_model_file(path: str | Path) -> dict[str, Any]:
    """
    Read the raw content of a saved safety-signal model file.

    :param path: the file
    :return: the payload (format, versions, metadata, extra, state_dict)
    :raises FileNotFoundError: no such file
    :raises ValueError: the file is truncated, corrupt or not a safety-signal model file
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no safety-signal model file at {path}")
    if not zipfile.is_zipfile(path):  # torch.save writes a zip archive; other files trip torch's legacy reader
        raise ValueError(f"{path} is not a readable safety-signal model file (not a torch zip archive)")
    try:
        payload = th.load(path, map_location="cpu", weights_only=True)
    except (RuntimeError, pickle.UnpicklingError, EOFError, zipfile.BadZipFile, ValueError, OSError, IndexError) as error:
        raise ValueError(f"{path} is not a readable safety-signal model file ({type(error).__name__}: {error})") from None
    if not isinstance(payload, dict) or payload.get("format") != FILE_FORMAT:
        raise ValueError(f"{path} is not a safety-signal model file (no '{FILE_FORMAT}' format marker)")
    if payload.get("format_version", 0) > FILE_FORMAT_VERSION:
        raise ValueError(
            f"{path} has format version {payload['format_version']}, this sb3-safety-layer {__version__} reads "
            f"up to {FILE_FORMAT_VERSION}: upgrade the package"
        )
    return payload
