"""Fault benchmark: real services on loopback, killed, flooded with hostile messages and files.

One run, this process listening on a free loopback port (peer mode), sim (real time, 100 Hz),
capture (automatic rest-to-rest traces) and feature-learner (trains every 3 traces) as processes,
a driver moving the arm down and up so that traces keep coming:

1. kills: ``--kills`` random SIGKILLs of each service while it works, each restarted at once.
   Reported: traces announced, announced traces missing from capture's store after the run (lost,
   goal 0), model files that do not load (corrupt, goal 0);
2. hostile messages: ``--hostile`` frames of every kind (garbage, truncated, deep header, huge
   integer, NaN, trailing bytes, oversized, wrong schema, schema-violating fields, long and newline
   names) on every key a service subscribes to. Reported: service exits (goal 0), messages counted
   as rejected, and the services' RSS before and after;
3. hostile files: capture and feature-learner stopped, junk and hostile files put into traces/ and
   features/ (a copy "(copy).npz", deep meta, wrong types, an npy header claiming 1e9 rows, a
   truncated model, temp files of interrupted writes), both restarted. Reported: failed starts
   (goal 0) and files quarantined;
4. back-pressure: capture SIGSTOPped for ``--stop-seconds`` (5 s) while the sim publishes 1 kHz
   states; the states per second the sim published meanwhile and the longest pause between them
   (seen by this process), and the loss capture recorded once it caught up, with the sim's state
   stream ``drop`` (ours) and, side by side, ``block`` (the naive policy).

Writes ``results/bench_faults.json`` and prints the table of the README.

    python bench/faults.py [--kills 3] [--hostile 20] [--stop-seconds 5 20]
"""

from __future__ import annotations

import argparse
import io
import json
import os
import random
import shutil
import signal
import sys
import tempfile
import time
import uuid
import zipfile
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # services/ of this checkout

import numpy as np  # noqa: E402
import zenoh  # noqa: E402

from ferl.features.learned import LearnedFeature  # noqa: E402
from ferl.sim import EEVelocity  # noqa: E402
from services.common import codec, messages  # noqa: E402
from services.common.bus import Bus, BusConfig, loopback_endpoint  # noqa: E402
from services.common.supervisor import Collector, ServiceGroup, wait_until  # noqa: E402

FEATURE = "table"


def rss_mb(pid: int) -> float:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except OSError:
        pass
    return float("nan")


def hostile_frames(good: bytes, rng: random.Random) -> list[bytes]:
    """One of every kind of hostile frame, derived from a valid one."""
    (hlen,) = np.frombuffer(good[8:12], "<u4")
    text = good[12:12 + int(hlen)]

    def reframe(t: bytes) -> bytes:
        return good[:8] + len(t).to_bytes(4, "little") + t + bytes((-(12 + len(t))) % 8) + good[12 + int(hlen) + (-(12 + int(hlen))) % 8:]

    deep = b"[" * 100_000 + b"]" * 100_000
    return [
        b"\x00garbage", good[: rng.randrange(1, len(good))], good + bytes(16), good + bytes(2 << 20),
        good[:8] + len(deep).to_bytes(4, "little") + deep,
        reframe(text.replace(b'"fields":{', b'"fields":{"x":' + b"9" * 5000 + b",")),
        reframe(text.replace(b'"fields":{', b'"fields":{"x":NaN,')),
        reframe(text.replace(b'"version":"', b'"version":"9')),
        codec.encode("trace-ack", {"event": "stored", "id": "x", "by": "me"}),
        bytes(rng.randrange(256) for _ in range(64)),
    ]


def hostile_commands() -> dict[str, list[bytes]]:
    """Schema-invalid commands (names too long or with a newline, absurd options), per command schema."""
    enc = lambda s, f: codec.encode(s, f, validate=False)  # noqa: E731
    return {
        "capture-command": [enc("capture-command", {"action": "record", "feature": "b" * n}) for n in (120, 300)]
        + [enc("capture-command", {"action": "record", "feature": "laptop\n"})],
        "feature-command": [enc("feature-command", {"action": "configure", "options": {"epochs": 10**9}}),
                            enc("feature-command", {"action": "configure", "options": {"hidden": [20000]}})],
        "command": [enc("command", {"kind": "reset", "id": -5}), enc("command", {"kind": "moon"})],
    }


def hostile_files(session_dir: Path) -> tuple[int, int]:
    """Junk in traces/ and features/; returns (files to be quarantined, temp files to be removed)."""
    tdir, fdir = session_dir / "traces", session_dir / "features"
    tdir.mkdir(parents=True, exist_ok=True)
    fdir.mkdir(parents=True, exist_ok=True)
    stored = sorted(tdir.glob("*.npz"))
    n = 0
    if stored:
        shutil.copy(stored[0], tdir / f"{stored[0].stem} (copy).npz")
        n += 1

    def npz(name: str, meta: bytes, states: bytes | None = None) -> None:
        m, s = io.BytesIO(), io.BytesIO()
        np.save(m, np.frombuffer(meta, np.uint8))
        np.save(s, np.zeros((3, 97)))
        with zipfile.ZipFile(tdir / name, "w") as z:
            z.writestr("meta.npy", m.getvalue())
            z.writestr("states.npy", states if states is not None else s.getvalue())

    base = {"format": "ferl.trace", "schema_version": "1.0", "order": "high_to_low"}
    header = io.BytesIO()
    np.lib.format.write_array_header_1_0(header, {"descr": "<f8", "fortran_order": False, "shape": (10**9, 97)})
    npz("9001-deep.npz", b"[" * 100_000 + b"]" * 100_000)
    npz("9002-prov.npz", json.dumps({**base, "provenance": 5}).encode())
    npz("9003-feat.npz", json.dumps({**base, "feature": 5}).encode())
    npz("9004-huge.npz", json.dumps(base).encode(), header.getvalue() + bytes(800))
    (tdir / "9005-junk.npz").write_bytes(b"PK\x03\x04 junk")
    (tdir / ".9006-x.npz.abcd.tmp").write_bytes(b"half")
    (fdir / "laptop.safetensors").write_bytes(b"\x10\x00\x00\x00\x00\x00\x00\x00{}")
    (fdir / f".{FEATURE}.safetensors.abcd.tmp").write_bytes(b"half")
    return n + 5 + 1, 2


class System:
    """sim, capture and feature-learner of one session, and this process as the hub."""

    def __init__(self, root: Path, sim_args: tuple[str, ...] = ()):
        self.endpoint = loopback_endpoint()
        self.session = f"faults-{uuid.uuid4().hex[:6]}"
        self.root = root
        self.session_dir = root / self.session
        self.bus = Bus(BusConfig(listen=(self.endpoint,)), self.session, "bench")
        self.bus.announce()
        self.group = ServiceGroup()
        self.common = ["--session", self.session, "--connect", self.endpoint, "--rerun", "off",
                       "--recordings", str(root), "--status-period", "0.5"]
        self.args = {"sim": ("--rate", "100", "--viewer", "off", "--no-interactions", *sim_args),
                     "capture": ("--feature", FEATURE, "--min-path", "0.05"),
                     "feature-learner": ("--feature", FEATURE, "--n-traces", "3", "--epochs", "5",
                                         "--field-points", "0", "--test-states", "0")}
        self.procs: dict = {}
        self.failed_starts = 0
        self.traces = Collector()
        self.bus.subscribe(self.bus.keys.traces_pattern, "trace", self.traces)
        self.models = Collector()
        self.bus.subscribe(self.bus.keys.feature_model(FEATURE), "learned-feature", self.models)

    def start(self, name: str) -> None:
        instance = f"{name}-{uuid.uuid4().hex[:6]}"
        self.procs[name] = self.group.start(name, *self.common, "--instance", instance, *self.args[name])
        if not self.bus.wait_for(name, 60, instance=instance):
            self.failed_starts += 1
            print(f"{name} failed to start: {self.procs[name].stderr()[-2000:]}", file=sys.stderr)

    def move(self, i: int) -> None:
        v = (0.0, 0.0, -0.12 if i % 2 == 0 else 0.12)
        self.bus.put_encoded(self.bus.keys.sim_cmd, "command", messages.encode_command(EEVelocity(v=v, duration=0.8), i))

    def status(self, name: str) -> dict:
        return self.bus.status(name, timeout=3.0)

    def close(self) -> None:
        self.group.close()
        self.bus.close()


def phase_kills(sys_: System, kills: int, rng: random.Random) -> dict:
    plan = [name for name in ("capture", "feature-learner", "sim") for _ in range(kills)]
    rng.shuffle(plan)
    i = 0
    for name in plan:
        t_end = time.monotonic() + rng.uniform(1.0, 3.0)
        while time.monotonic() < t_end:  # keep the arm moving: traces keep coming
            sys_.move(i)
            i += 1
            time.sleep(1.2)
        sys_.procs[name].kill()
        sys_.start(name)
    for _ in range(6):
        sys_.move(i)
        i += 1
        time.sleep(1.2)
    time.sleep(3.0)
    announced = {m.fields["id"] for m in sys_.traces.messages}
    index = sys_.bus.query(sys_.bus.keys.capture_traces + "?index", "trace-index", timeout=5.0)
    stored = {t["id"] for t in index[0].fields["traces"]} if index else set()
    on_disk = {p.stem for p in (sys_.session_dir / "traces").glob("*.npz")}
    corrupt = 0
    for p in (sys_.session_dir / "features").glob("*.safetensors"):
        try:
            LearnedFeature.load(p)
        except ValueError:
            corrupt += 1
    return {"kills": len(plan), "traces_announced": len(announced), "traces_lost": len(announced - (stored & on_disk)),
            "models_announced": len(sys_.models), "models_corrupt": corrupt}


def phase_hostile(sys_: System, per_key: int, rng: random.Random) -> dict:
    k = sys_.bus.keys
    rss_before = {n: rss_mb(p.pid) for n, p in sys_.procs.items()}
    rejected_before = {n: sys_.status(n).get("counters", {}).get("rejected", 0) for n in sys_.procs}
    good = {"state": messages.encode_state(__import__("ferl.sim", fromlist=["Simulator"]).Simulator().state(), 0, "x"),
            "command": messages.encode_command(EEVelocity(v=(0.0, 0.0, 0.0), duration=0.1), 1),
            "capture-command": codec.encode("capture-command", {"action": "discard"}),
            "feature-command": codec.encode("feature-command", {"action": "reset"}),
            "trace-ack": codec.encode("trace-ack", {"event": "stored", "id": "x", "by": "me"})}
    trace = next(iter(sys_.traces.messages), None)
    keys = {k.sim_state: "state", k.sim_cmd: "command", k.capture_cmd: "capture-command",
            k.feature_cmd(FEATURE): "feature-command", f"{k.prefix}/capture/trace/9999-{FEATURE}": "trace"}
    bad_commands = hostile_commands()
    sent = 0
    for key, schema in keys.items():
        base = good.get(schema) or (messages.encode_trace(messages.trace(trace), "9999-table", "traces/x.npz")
                                    if trace is not None else good["trace-ack"])
        frames = hostile_frames(base, rng) + bad_commands.get(schema, [])
        for j in range(per_key):
            sys_.bus.zenoh.put(key, frames[j % len(frames)], congestion_control=zenoh.CongestionControl.BLOCK)
            sent += 1
    time.sleep(3.0)
    exits = sum(1 for p in sys_.procs.values() if not p.running)
    rejected = sum(sys_.status(n).get("counters", {}).get("rejected", 0) - rejected_before[n] for n in sys_.procs)
    return {"hostile_sent": sent, "hostile_keys": len(keys), "exits": exits, "rejected": int(rejected),
            "rss_mb_before": {n: round(v, 1) for n, v in rss_before.items()},
            "rss_mb_after": {n: round(rss_mb(p.pid), 1) for n, p in sys_.procs.items()}}


def phase_files(sys_: System) -> dict:
    for name in ("capture", "feature-learner"):
        sys_.procs[name].stop()
    bad, tmp = hostile_files(sys_.session_dir)
    before = sys_.failed_starts
    for name in ("capture", "feature-learner"):
        sys_.start(name)
    c = [sys_.status(n).get("counters", {}) for n in ("capture", "feature-learner")]
    return {"hostile_files": bad, "temp_files": tmp, "failed_starts": sys_.failed_starts - before,
            "quarantined": int(sum(x.get("quarantined", 0) for x in c)),
            "temp_removed": int(sum(x.get("removed_tmp", 0) for x in c))}


def phase_backpressure(root: Path, congestion: str, seconds: float = 5.0) -> dict:
    sys_ = System(root, ("--rate", "1000", "--physics-rate", "1000", "--state-congestion", congestion))
    try:
        states = Collector()
        sys_.bus.subscribe(sys_.bus.keys.sim_state, "state", lambda m, key: states(time.monotonic(), m.fields["seq"]))
        sys_.start("capture")
        sys_.start("sim")
        time.sleep(1.0)
        nb, tb = len(states), time.monotonic()
        time.sleep(2.0)
        cap = sys_.procs["capture"]
        n0, t0 = len(states), time.monotonic()
        cap.signal(signal.SIGSTOP)
        time.sleep(seconds)
        n1, t1 = len(states), time.monotonic()
        cap.signal(signal.SIGCONT)
        resumed_at = states.items[-1][1]  # capture has caught up once it has handled this seq

        def caught_up() -> bool:
            info = sys_.status("capture").get("info", {})
            return (info.get("last_seq") or -1) >= resumed_at

        wait_until(caught_up, 30, interval=0.5)
        c = sys_.status("capture").get("counters", {})
        arrivals = np.array([t for t, _, _ in states.items if t0 <= t <= t1])
        pause = float(np.diff(arrivals).max()) if len(arrivals) > 1 else seconds
        return {"congestion": congestion, "stop_s": seconds, "sim_rate_hz": 1000,
                "published_hz_before": round((n0 - nb) / (t0 - tb), 1),
                "published_hz_while_stopped": round((n1 - n0) / (t1 - t0), 1),
                "longest_pause_ms": round(pause * 1e3, 1),
                "capture_lost_recorded": int(c.get("lost", 0)), "capture_gaps": int(c.get("gaps", 0))}
    finally:
        sys_.close()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--kills", type=int, default=3, help="SIGKILLs of each service")
    p.add_argument("--hostile", type=int, default=20, help="hostile messages per key")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default="results/bench_faults.json")
    p.add_argument("--backpressure-only", action="store_true", help="only phase 4")
    p.add_argument("--stop-seconds", type=float, nargs="+", default=[5.0], help="how long capture is SIGSTOPped")
    args = p.parse_args(argv)
    rng = random.Random(args.seed)
    root = Path(tempfile.mkdtemp(prefix="ferl-faults-"))
    out: dict = {"config": vars(args)}
    if args.backpressure_only:
        for b in (phase_backpressure(root, c, t) for t in args.stop_seconds for c in ("drop", "block")):
            print(json.dumps(b))
        return 0
    sys_ = System(root)
    try:
        for name in ("capture", "feature-learner", "sim"):
            sys_.start(name)
        t0 = time.perf_counter()
        out["kills"] = phase_kills(sys_, args.kills, rng)
        out["hostile"] = phase_hostile(sys_, args.hostile, rng)
        out["files"] = phase_files(sys_)
        out["files"]["failed_starts_total"] = sys_.failed_starts
        out["seconds"] = round(time.perf_counter() - t0, 1)
    finally:
        sys_.close()
    out["backpressure"] = [phase_backpressure(root, c, t) for t in args.stop_seconds for c in ("drop", "block")]
    shutil.rmtree(root, ignore_errors=True)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=2))
    k, h, f = out["kills"], out["hostile"], out["files"]
    print(f"| fault | load | result |\n|---|---|---|\n"
          f"| SIGKILL | {k['kills']} ({args.kills} per service) | {k['traces_announced']} traces announced, "
          f"{k['traces_lost']} lost; {k['models_announced']} models, {k['models_corrupt']} corrupt |\n"
          f"| hostile messages | {h['hostile_sent']} on {h['hostile_keys']} keys | {h['exits']} exits, "
          f"{h['rejected']} rejected |\n"
          f"| hostile files at start-up | {f['hostile_files']} bad + {f['temp_files']} temp files | "
          f"{f['failed_starts']} failed starts, {f['quarantined']} quarantined, {f['temp_removed']} temp removed |\n"
          f"| memory (RSS MB) | before -> after hostile | "
          + ", ".join(f"{n} {h['rss_mb_before'][n]} -> {h['rss_mb_after'][n]}" for n in h["rss_mb_before"]) + " |")
    for b in out["backpressure"]:
        print(f"| capture SIGSTOPped {b['stop_s']:.0f} s, state stream {b['congestion']} | sim at "
              f"{b['sim_rate_hz']} Hz | {b['published_hz_before']} states/s before, "
              f"{b['published_hz_while_stopped']} while stopped (longest pause {b['longest_pause_ms']:.0f} ms); capture "
              f"recorded {b['capture_lost_recorded']} lost in {b['capture_gaps']} gaps |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
