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

from ferl.errors import FerlError

_ALLOWED = {  # what numpy's ndarray.__reduce__ emits, in numpy 1.x and 2.x spelling
    ("numpy.core.multiarray", "_reconstruct"),
    ("numpy._core.multiarray", "_reconstruct"),
    ("numpy", "ndarray"),
    ("numpy", "dtype"),
}


class UnsafePickle(FerlError, ValueError):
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


MAX_ITEMS = 1_000_000
"""Most objects (containers, numbers, arrays) a pickle may hold in all; shared references count
each time they are reached, so a few KB of nested references ("billion laughs") are refused."""


def _check(obj: Any, source: str, max_items: int = MAX_ITEMS) -> None:
    """Walk ``obj`` (iteratively, at most 4 levels of lists/tuples, at most ``max_items`` objects)."""
    stack = [(obj, 0)]
    seen = 0
    while stack:
        item, depth = stack.pop()
        seen += 1
        if seen > max_items:
            raise UnsafePickle(f"{source}: more than {max_items} objects (nested references?); refused")
        if isinstance(item, np.ndarray):
            if item.dtype.kind not in "fiub":
                raise UnsafePickle(f"{source}: array of dtype {item.dtype} refused (numbers only)")
            continue
        if isinstance(item, (list, tuple)) and depth < 4:
            if seen + len(stack) + len(item) > max_items:
                raise UnsafePickle(f"{source}: more than {max_items} objects (nested references?); refused")
            stack.extend((x, depth + 1) for x in item)
            continue
        if isinstance(item, (float, int)) and not isinstance(item, bool):
            continue
        raise UnsafePickle(f"{source}: refused object of type {type(item).__name__}")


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
