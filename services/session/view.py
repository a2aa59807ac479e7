"""``ferl session view``: the session's Rerun files and its MCAP data in one Rerun viewer.

Rerun opens ``session.mcap`` itself (its MCAP loader shows every channel, schema and statistics).
So that the recorded numbers are also plotted, the joint angles and velocities of the state
channel are written, on the ``sim_time`` timeline and in the session's own recording (same
recording id as the services' ``.rrd`` files), to ``<session>/session-states.rrd`` first.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np

from ..common import codec
from .reader import Session

STATES_RRD = "session-states.rrd"


def states_rrd(rec: Session, path: Path) -> int:
    """Write the state channel's q and dq as scalar series to ``path``; returns the states written."""
    import rerun as rr

    from ..common import viz

    session = rec.session
    t, q, dq = [], [], []
    for e in rec.entries():
        if e.schema == "state" and e.bus:
            try:
                m = e.message()
            except codec.CodecError:
                continue
            t.append(m.fields["sim_time"])
            q.append(m.arrays["q"])
            dq.append(m.arrays["dq"])
    stream = rr.RecordingStream(viz.APPLICATION_ID, recording_id=viz.recording_id(session))
    stream.save(path)
    if t:
        times = rr.TimeColumn(viz.SIM_TIME, duration=np.asarray(t))
        for name, values in (("q", q), ("dq", dq)):
            a = np.asarray(values, dtype=float)
            for j in range(a.shape[1]):
                stream.send_columns(f"mcap/state/{name}/joint_{j + 1}", indexes=[times],
                                    columns=rr.Scalars.columns(scalars=a[:, j]))
    stream.flush()
    stream.disconnect()
    return len(t)


def view_command(rec: Session, states: Path | None) -> list[str]:
    """The ``rerun`` command line that opens everything of the session."""
    session_dir = rec.path
    rrds = sorted(p for p in session_dir.glob("*.rrd") if p.name != STATES_RRD)
    return [sys.executable, "-m", "rerun", *map(str, rrds), *([str(states)] if states else []),
            *(str(f.path) for f in rec.files)]


def view(rec: Session, *, dry_run: bool = False) -> int:
    """Write the states file, then run the viewer (``dry_run``: print the command instead)."""
    states = rec.path / STATES_RRD
    states_rrd(rec, states)
    cmd = view_command(rec, states)
    if dry_run:
        print(" ".join(cmd))
        return 0
    return subprocess.call(cmd)
