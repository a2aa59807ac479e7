"""Conversions between ``ferl`` objects and bus messages (the parts of each schema that carry them)."""

from __future__ import annotations

import time
from typing import TYPE_CHECKING, Any

import numpy as np

from ferl.capture.segmentation import Sample
from ferl.features.traces import FeatureTrace
from ferl.sim.commands import Command, command_from_parts
from ferl.sim.simulator import SimState
from ferl.state import assemble_states
from .codec import Message, encode

if TYPE_CHECKING:
    from .bus import Bus

MAX_TRACE_STATES = 10_000
"""Most states in one trace (``schemas/trace.json``: the ``maximum`` of the states' first dimension)."""


# --- state ---------------------------------------------------------------------------------------
def encode_state(s: SimState, seq: int, instance: str, *, rate: float | None = None,
                 physics_rate: float | None = None, wall_time: float | None = None, boot: str | None = None) -> bytes:
    """A ``state`` message of ``s`` with publish counter ``seq`` of the stream ``(instance, boot)``
    (wall time stamped now by default)."""
    fields = {"seq": int(seq), "boot": boot, "step": int(s.step), "sim_time": float(s.time),
              "wall_time": time.time() if wall_time is None else float(wall_time), "instance": instance,
              "object_labels": list(s.object_labels), "cmd_id": int(s.cmd_id), "cmd_kind": s.cmd_kind,
              "cmd_active": bool(s.cmd_active), "rate": rate, "physics_rate": physics_rate}
    arrays = {"q": s.q, "dq": s.dq, "tau": s.tau, "tau_ext": s.tau_ext, "fingers": s.fingers, "rot": s.rot,
              "pos": s.pos, "objects": s.objects}
    return encode("state", fields, arrays)


def sim_state(msg: Message) -> SimState:
    """The :class:`SimState` of a ``state`` message."""
    f, a = msg.fields, msg.arrays
    return SimState(step=f["step"], time=f["sim_time"], q=a["q"], dq=a["dq"], tau=a["tau"], tau_ext=a["tau_ext"],
                    fingers=a["fingers"], rot=a["rot"], pos=a["pos"], objects=a["objects"],
                    object_labels=tuple(f["object_labels"]), cmd_id=f["cmd_id"], cmd_kind=f["cmd_kind"],
                    cmd_active=f["cmd_active"])


def state_vector(msg: Message) -> np.ndarray:
    """The (97,) raw state of a ``state`` message."""
    a = msg.arrays
    return assemble_states(a["q"], a["rot"], a["pos"], a["objects"])


def sample(msg: Message) -> Sample:
    """The segmentation :class:`Sample` of a ``state`` message."""
    a = msg.arrays
    return Sample(seq=msg.fields["seq"], time=msg.fields["sim_time"], q=a["q"], dq=a["dq"], ee=a["pos"][-1],
                  objects=a["objects"])


# --- commands ------------------------------------------------------------------------------------
def encode_command(cmd: Command, cmd_id: int | None = None) -> bytes:
    fields, arrays = cmd.parts()
    if cmd_id is not None:
        fields["id"] = int(cmd_id)
    return encode("command", fields, arrays)


def command(msg: Message) -> tuple[Command, int]:
    """(command, id) of a ``command`` message; raises ferl.sim.CommandError when it is invalid."""
    return command_from_parts(msg.fields, msg.arrays), int(msg.fields.get("id", -1))


# --- traces --------------------------------------------------------------------------------------
def encode_trace(trace: FeatureTrace, trace_id: str, path: str, *, source: str | None = None,
                 stored_at: float | None = None) -> bytes:
    """The ``trace`` message announcing ``trace`` (stored at ``path``, relative to the session folder)."""
    p = dict(trace.provenance)
    fields: dict[str, Any] = {
        "id": trace_id, "feature": trace.feature, "name": trace.name, "v0": trace.v0, "vn": trace.vn,
        "source": source or p.get("source", "file"), "n": len(trace), "path": path,
        "start_seq": p.get("start_seq"), "end_seq": p.get("end_seq"),
        "start_time": p.get("start_time"), "end_time": p.get("end_time"),
        "stored_at": stored_at if stored_at is not None else p.get("stored_at"),
        "gaps": p.get("gaps", []), "provenance": p,
    }
    return encode("trace", fields, {"states": trace.states, "timestamps": trace.timestamps})


def trace(msg: Message) -> FeatureTrace:
    """The :class:`FeatureTrace` of a ``trace`` message (provenance gains the trace id and path)."""
    f = msg.fields
    prov = dict(f.get("provenance", {}))
    prov.update({"trace_id": f["id"], "path": f["path"], "source": f["source"]})
    return FeatureTrace(states=msg.arrays["states"], v0=f["v0"], vn=f["vn"], feature=f["feature"],
                        name=f.get("name", f["id"]), timestamps=msg.arrays.get("timestamps"), provenance=prov)


def fetch_traces(bus: "Bus", feature: str | None = None, timeout: float = 10.0) -> list[FeatureTrace]:
    """Every trace capture has stored in the session (a late joiner catching up), oldest first.

    Waits (liveliness) until a capture instance is alive, then queries ``capture/traces``;
    [] when no capture appears within ``timeout``.
    """
    if not bus.wait_for("capture", timeout):
        return []
    selector = bus.keys.capture_traces + (f"?feature={feature}" if feature else "")
    return [trace(m) for m in bus.query(selector, "trace", timeout=timeout)]
