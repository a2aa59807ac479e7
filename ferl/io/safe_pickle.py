"""A restricted unpickler for the original FERL dataset files.

``pickle`` runs arbitrary code on load. This reader admits only what numpy arrays, lists, tuples
and floats need (the ndarray reconstructor and dtype); any other global (``os.system``,
``builtins.eval``, ...) raises ``UnsafePickle`` before anything is constructed.
"""

from __future__ import annotations

import io
import pickle
from pathlib import Path
from typing import Any

import numpy as np

_ALLOWED = {  # what numpy's ndarray.__reduce__ emits, in numpy 1.x and 2.x spelling
    ("numpy.core.multiarray", "_reconstruct"),
    ("numpy._core.multiarray", "_reconstruct"),
    ("numpy", "ndarray"),
    ("numpy", "dtype"),
}


class UnsafePickle(ValueError):
    """The pickle asks for something other than numpy arrays, lists, tuples and floats."""


class _Restricted(pickle.Unpickler):
    def __init__(self, fh: io.BufferedIOBase, source: str) -> None:
        super().__init__(fh, encoding="latin1")
        self._source = source

    def find_class(self, module: str, name: str) -> Any:
        if (module, name) in _ALLOWED:
            return super().find_class(module.replace("numpy.core", "numpy._core"), name)
        raise UnsafePickle(
            f"{self._source}: refused to unpickle {module}.{name}: only numpy arrays, lists, tuples "
            "and floats are allowed (a pickle can run arbitrary code)"
        )


def _check(obj: Any, source: str, depth: int = 0) -> None:
    if isinstance(obj, np.ndarray):
        if obj.dtype.kind not in "fiub":
            raise UnsafePickle(f"{source}: array of dtype {obj.dtype} refused (numbers only)")
        return
    if isinstance(obj, (list, tuple)) and depth < 4:
        for item in obj:
            _check(item, source, depth + 1)
        return
    if isinstance(obj, (float, int)) and not isinstance(obj, bool):
        return
    raise UnsafePickle(f"{source}: refused object of type {type(obj).__name__}")


def load_restricted(path: str | Path) -> Any:
    """Load a pickle of numpy arrays / lists / tuples / floats; anything else raises UnsafePickle."""
    path = Path(path)
    data = path.read_bytes()
    try:
        obj = _Restricted(io.BytesIO(data), str(path)).load()
    except UnsafePickle:
        raise
    except Exception as exc:  # truncated or corrupt file
        raise ValueError(f"{path}: not a readable pickle ({type(exc).__name__}: {exc})") from None
    _check(obj, str(path))
    return obj
