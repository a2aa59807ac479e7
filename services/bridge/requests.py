"""What the teaching page may ask the bridge: one JSON object per request, checked field by field.

Every request is ``{"action": NAME, ...}``; :func:`parse` returns ``(action, fields)`` with the
fields converted and in range, or raises :class:`BadRequest` naming the field at fault, which the web
layer answers with ``400 {"error": ..., "field": ...}``. Nothing here touches the bus.
"""

from __future__ import annotations

import math
from typing import Any, Callable

from ferl.errors import FerlError
from ferl.robot.jaco import N_JOINTS
from ..common.keys import MAX_TRACE_ID, BadName, check_name

MAX_REQUEST_BYTES = 64 * 1024
"""Largest request body (HTTP) or WebSocket message the bridge reads."""


class BadRequest(FerlError, ValueError):
    """A page request is malformed; ``field`` names the field (``action``, ``v``, ``v0``, ...)."""


def _number(name: str, lo: float, hi: float) -> Callable[[Any], float]:
    def check(value: Any) -> float:
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) \
                or not lo <= value <= hi:
            raise BadRequest(f"expected a number in [{lo:g}, {hi:g}], got {value!r}", field=name)
        return float(value)

    return check


def _vector(name: str, n: int, lo: float, hi: float) -> Callable[[Any], list[float]]:
    def check(value: Any) -> list[float]:
        if not isinstance(value, list) or len(value) != n:
            raise BadRequest(f"expected a list of {n} numbers in [{lo:g}, {hi:g}], got {value!r}", field=name)
        return [_number(f"{name}[{i}]", lo, hi)(v) for i, v in enumerate(value)]

    return check


def _integer(name: str, lo: int, hi: int) -> Callable[[Any], int]:
    def check(value: Any) -> int:
        if isinstance(value, bool) or not isinstance(value, int) or not lo <= value <= hi:
            raise BadRequest(f"expected an integer in [{lo}, {hi}], got {value!r}", field=name)
        return value

    return check


def _name(name: str, max_length: int = 64) -> Callable[[Any], str]:
    def check(value: Any) -> str:
        try:
            return check_name(name, value, max_length)
        except BadName as exc:
            raise BadRequest(exc.problem, field=name) from None

    return check


REQUESTS: dict[str, dict[str, tuple[Callable[[Any], Any], bool]]] = {
    # action: {field: (check, required)}
    "jog": {"v": (_vector("v", 3, -1, 1), False), "w": (_vector("w", 3, -1, 1), False),
            "fine": (lambda v: bool(v), False)},
    "joint": {"index": (_integer("index", 0, N_JOINTS - 1), True), "value": (_number("value", -2 * math.pi, 2 * math.pi), True)},
    "move_to": {"x": (_number("x", -1.5, 1.5), True), "y": (_number("y", -1.5, 1.5), True),
                "z": (_number("z", -0.5, 1.5), True)},
    "undo": {},
    "feature": {"name": (_name("name"), True)},
    "labels": {"v0": (_number("v0", 0, 1), False), "vn": (_number("vn", 0, 1), False)},
    "record": {},
    "stop": {},
    "discard": {},
    "delete": {"trace": (_name("trace", MAX_TRACE_ID), True)},
    "train": {"feature": (_name("feature"), False)},
    "start_task": {},
    "push": {"direction": (_vector("direction", 2, -1, 1), True), "force": (_number("force", 1, 60), False)},
}
"""Every request the page can send, with the checks of its fields."""


def parse(body: Any) -> tuple[str, dict[str, Any]]:
    """``(action, checked fields)`` of a request body (a decoded JSON value)."""
    if not isinstance(body, dict):
        raise BadRequest(f"expected a JSON object {{\"action\": ...}}, got {type(body).__name__}", field="request")
    action = body.get("action")
    if action not in REQUESTS:
        raise BadRequest(f"expected one of {sorted(REQUESTS)}, got {action!r}", field="action")
    spec = REQUESTS[action]
    unknown = sorted(set(body) - set(spec) - {"action"})
    if unknown:
        raise BadRequest(f"unknown field(s) {unknown} for {action!r}; allowed: {sorted(spec)}", field=unknown[0])
    out: dict[str, Any] = {}
    for name, (check, required) in spec.items():
        if name in body:
            out[name] = check(body[name])
        elif required:
            raise BadRequest(f"required by {action!r}", field=name)
    if action == "jog" and "v" not in out and "w" not in out:
        raise BadRequest("a jog needs v (linear) or w (angular), each 3 numbers in [-1, 1]", field="v")
    return action, out
