"""How tests/data/legacy-1.0/session.mcap was written: with the layout-1.0 ``SessionWriter`` (JSON
records, one channel per bus key), before layout 2.0 replaced it; this script ran against that
writer and no longer runs. ``frames.json`` holds the SHA-256 of every bus frame the 1.0 reader
rebuilt from it, which the 2.0 readers must rebuild alike (tests/services/test_recorder.py)."""
import sys, time
sys.path.insert(0, '.')
import numpy as np
from ferl.features.traces import FeatureTrace
from ferl.sim import JointVelocity, Simulator
from ferl.state import make_states
from services.common import codec, messages
from services.common import recording as R
from services.recorder.writer import SessionWriter, WriterConfig
s = "legacy-1.0"
w = SessionWriter(__import__('pathlib').Path("tests/data/legacy-1.0/session.mcap"), s, WriterConfig(fsync=False))
sim = Simulator(); t0 = 1_797_000_000_000_000_000
for i in range(60):
    sim.step(5)
    w.write_frame(f"ferl/{s}/sim/state", messages.encode_state(sim.state(), i, "sim-legacy", rate=100.0, physics_rate=500.0, wall_time=(t0 + i*10_000_000)/1e9, boot="0123abcd"), t0 + i * 10_000_000 + 500_000, t0 + i*10_000_000)
rng = np.random.default_rng(0)
q = rng.uniform(-1, 1, (30, 7))
tr = FeatureTrace(states=make_states(q, np.tile([0.1, 0.2, 0.3, 0.4, 0.5, 0.6], (30, 1))), v0=0.8, vn=0.1, feature="laptop", name="0001-laptop", timestamps=np.linspace(0, 1, 30), provenance={"source": "explicit", "gaps": []})
w.write_frame(f"ferl/{s}/capture/trace/0001-laptop", messages.encode_trace(tr, "0001-laptop", "traces/0001-laptop.npz", stored_at=1.5), t0 + 300_000_000)
w.write_frame(f"ferl/{s}/sim/cmd", messages.encode_command(JointVelocity(np.array([0.1, -0.2, 0, 0, 0, 0, 0.3]), 0.1), 3), t0 + 310_000_000)
w.write_frame(f"ferl/{s}/capture/cmd", codec.encode("capture-command", {"action": "record", "feature": "table", "v0": 0.9, "id": 2}), t0 + 320_000_000)
w.write_frame(f"ferl/{s}/capture/cmd", b"not a ferl frame", t0 + 330_000_000)
w.write_local(R.LIVELINESS, {"service": "sim", "instance": "sim-legacy", "kind": "put"}, t0)
w.close()
