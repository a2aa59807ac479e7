"""The sim's ``interaction`` messages: pushes detected from joint torques (:mod:`ferl.sim.interaction`).

Key ``ferl/<session>/sim/interaction`` (:func:`interaction_key`). The sim publishes each
interaction twice: ``phase: start`` with its first sample as soon as a joint torque exceeds its
threshold, and ``phase: end`` with every sample (100 Hz) once all torques have stayed below the
thresholds for the release time. While it lasts, its samples so far are also published on
``.../sim/interaction/progress`` (:func:`progress_key`, phase ``progress``) at the sim's
``interaction_progress`` rate (20 Hz of sim time by default).
"""

from __future__ import annotations

import numpy as np

from ferl.sim.interaction import Interaction, InteractionConfig, InteractionEvent
from ..common.codec import Message, encode
from ..common.keys import Keys


def interaction_key(keys: Keys) -> str:
    """``ferl/<session>/sim/interaction``."""
    return f"{keys.prefix}/sim/interaction"


def progress_key(keys: Keys) -> str:
    """``ferl/<session>/sim/interaction/progress``: an interaction in progress, its samples so far
    (phase ``progress``, every ``1 / interaction_progress`` s of sim time while it lasts), so that a
    listener can start on it before it ends."""
    return f"{interaction_key(keys)}/progress"


def encode_interaction(event: InteractionEvent, instance: str, config: InteractionConfig) -> bytes:
    """The ``interaction`` message of a detector event."""
    it = event.interaction
    fields = {"id": it.id, "phase": event.phase, "instance": instance, "start_time": it.start_time,
              "end_time": it.end_time, "duration": it.duration if it.end_time is not None else None,
              "cmd_id": it.cmd_id, "n_waypoints": it.n_waypoints, "index": it.first_index, "n": len(it.t),
              "rate": config.rate, "thresholds": list(config.thresholds), "peak_torque": it.peak_torque}
    arrays = {"t": it.t, "index": it.index.astype(np.int64), "tau": it.tau, "q": it.q, "q_ref": it.q_ref,
              "ee": it.ee, "force": it.force}
    return encode("interaction", fields, arrays)


def interaction(msg: Message) -> Interaction:
    """The :class:`Interaction` of an ``interaction`` message."""
    f, a = msg.fields, msg.arrays
    m = len(a["t"])
    return Interaction(int(f["id"]), int(f["cmd_id"]), int(f.get("n_waypoints", 0)), np.array(a["t"]),
                       np.array(a["index"], dtype=np.int64), np.array(a["tau"]), np.array(a["q"]), np.array(a["q_ref"]),
                       np.array(a["ee"]), np.array(a["force"]) if "force" in a else np.zeros((m, 3)),
                       f.get("end_time"))
