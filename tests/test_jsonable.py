"""ferl.jsonable: one conversion to JSON-ready values, with one rule for NaN and infinities."""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ferl.jsonable import jsonable


@dataclass
class _Config:
    lr: float = 0.5
    sizes: tuple[int, ...] = (1, 2)


def test_numpy_tuples_paths_and_dataclasses_become_plain_json():
    value = {1: np.arange(3), "a": (np.float32(0.5), np.int64(2), np.bool_(True)), "p": Path("/x"), "c": _Config()}
    out = jsonable(value)
    assert out == {"1": [0, 1, 2], "a": [0.5, 2, True], "p": "/x", "c": {"lr": 0.5, "sizes": [1, 2]}}
    assert type(out["a"][1]) is int and type(out["a"][2]) is bool
    json.dumps(out, allow_nan=False)


def test_every_non_finite_float_becomes_null():
    out = jsonable({"x": [math.nan, math.inf, -np.inf, np.float32("nan")], "a": np.array([1.0, np.nan])})
    assert out == {"x": [None, None, None, None], "a": [1.0, None]}
    assert json.dumps(out, allow_nan=False) == '{"x": [null, null, null, null], "a": [1.0, null]}'


def test_anything_else_is_written_as_its_string():
    assert jsonable({"f": complex(1, 2)}) == {"f": "(1+2j)"}
