"""The one conversion of ferl's values to JSON-ready ones (results, reward metadata, logs).

Rules: dataclass instances become dicts, dict keys strings, tuples lists, NumPy arrays and scalars
Python lists and numbers, paths strings; a non-finite float (NaN, +-inf) becomes ``None`` (JSON
``null``: ``json.dumps`` would otherwise write the non-standard ``NaN`` / ``Infinity``); anything
else is written as its ``str``.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Any

import numpy as np


def jsonable(value: Any) -> Any:
    """``value`` converted by the rules of the module docstring."""
    if isinstance(value, dict):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return jsonable(value.tolist())
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        return float(value) if math.isfinite(value) else None
    if isinstance(value, str) or value is None:
        return value
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return jsonable(dataclasses.asdict(value))
    if isinstance(value, Path):
        return str(value)
    return str(value)
