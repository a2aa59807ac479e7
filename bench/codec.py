"""Benchmark: validating message headers with the codec's own validator vs fastjsonschema vs jsonschema.

For real messages of the live system (a state as the sim sends it at 100 Hz, a 30-state trace, a
trajectory command, a status, a capture command, a training progress) this times, in the same run:

* ``decode``: the whole ``codec.decode`` (framing, JSON, limits, validation, arrays), for scale;
* ``home``: ``Schema.validate`` as ``decode`` calls it (descriptor sets seen before take the fast path);
* ``home-full``: the compiled home-made check of the whole header (``compile_schema``), no cache;
* ``fastjsonschema``: ``fastjsonschema.compile(schema)`` (generated Python code), the same header;
* ``jsonschema``: ``Draft202012Validator(schema).is_valid``.

Each is microseconds per header, the best of ``--repeat`` rounds. Then it checks that each standard
validator gives the verdict the codec's checks must keep on invalid headers (a name with a trailing
newline, an over-long name, a wrong ``prefixItems`` shape, NaN, a bool for an integer, ...).

Writes ``results/bench_codec.json`` and prints a table.

    python bench/codec.py [--repeat 5] [--quick]
"""

from __future__ import annotations

import argparse
import copy
import json
import platform
import struct
import sys
import time
from importlib.metadata import version
from pathlib import Path
from typing import Any, Callable

import fastjsonschema
import jsonschema
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # services/ of this checkout

import numpy as np

from ferl.features.traces import FeatureTrace
from ferl.sim import ExecuteTrajectory, Simulator
from ferl.state import make_states
from services.common import codec, messages

ROOT = Path(__file__).resolve().parents[1]


def header_of(payload: bytes) -> dict[str, Any]:
    (hlen,) = struct.unpack_from("<I", payload, 8)
    return json.loads(payload[12:12 + hlen])


def real_messages() -> dict[str, bytes]:
    """One payload of each message type, made the way the services make them."""
    sim = Simulator()
    q = np.linspace(np.zeros(7), np.full(7, 0.5), 30) + 3.0
    trace = FeatureTrace(make_states(q, np.zeros(6)), v0=0.8, vn=0.1, feature="laptop", name="0001-laptop",
                         timestamps=np.linspace(0, 2, 30), provenance={"source": "auto", "gaps": [], "start_seq": 4})
    command = ExecuteTrajectory(waypoints=np.linspace(np.zeros(7), np.full(7, 0.3), 20), times=np.linspace(0, 2, 20))
    return {
        "state": messages.encode_state(sim.state(), 3, "sim-1", rate=100.0, physics_rate=500.0, boot="0123456789abcdef"),
        "trace": messages.encode_trace(trace, "0001-laptop", "traces/0001-laptop.npz", stored_at=time.time()),
        "command": messages.encode_command(command, 7),
        "service-status": codec.encode("service-status", {
            "service": "sim", "instance": "host-1", "session": "s", "pid": 1, "state": "ready", "uptime": 3.0,
            "wall_time": time.time(), "counters": {"rejected.malformed": 2, "published": 300}, "info": {"seq": 300}}),
        "capture-command": codec.encode("capture-command", {"action": "record", "feature": "laptop", "id": 4}),
        "training-progress": codec.encode("training-progress", {"name": "laptop", "phase": "training", "epoch": 3,
                                                                "epochs": 100, "loss": 0.2}),
    }


def invalid_headers(valid: dict[str, dict[str, Any]]) -> list[tuple[str, str, dict[str, Any]]]:
    """(schema, what is wrong, header) that every validator must reject."""
    def changed(name: str, edit: Callable[[dict], None]) -> dict[str, Any]:
        h = copy.deepcopy(valid[name])
        edit(h)
        return h

    out = [
        ("capture-command", "name with a trailing newline", changed("capture-command",
                                                                     lambda h: h["fields"].update(feature="laptop\n"))),
        ("capture-command", "name of 65 characters", changed("capture-command",
                                                              lambda h: h["fields"].update(feature="a" * 65))),
        ("capture-command", "unknown action", changed("capture-command", lambda h: h["fields"].update(action="explode"))),
        ("state", "bool for an integer", changed("state", lambda h: h["fields"].update(seq=True))),
        ("state", "negative seq", changed("state", lambda h: h["fields"].update(seq=-1))),
        ("state", "missing array", changed("state", lambda h: h["arrays"].pop(next(iter(h["arrays"]))))),
        ("state", "wrong array shape", changed("state", lambda h: next(iter(h["arrays"].values())).update(shape=[6]))),
        ("training-progress", "string epoch", changed("training-progress", lambda h: h["fields"].update(epoch="3"))),
        ("training-progress", "negative epoch", changed("training-progress", lambda h: h["fields"].update(epoch=-1))),
        ("trace", "states of 96 columns (prefixItems)", changed("trace", lambda h: h["arrays"]["states"].update(
            shape=[h["arrays"]["states"]["shape"][0], 96]))),
        ("trace", "trace id with a trailing newline", changed("trace", lambda h: h["fields"].update(id="0001-laptop\n"))),
        ("service-status", "unknown state", changed("service-status", lambda h: h["fields"].update(state="asleep"))),
        ("command", "unknown kind", changed("command", lambda h: h["fields"].update(kind="dance"))),
    ]
    return out


def best_us(fn: Callable[[], Any], n: int, repeat: int) -> float:
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        for _ in range(n):
            fn()
        best = min(best, (time.perf_counter() - t0) / n)
    return best * 1e6


def home_verdict(sch: codec.Schema, header: dict) -> bool:
    try:
        sch.validate(header)
        return True
    except codec.SchemaViolation:
        return False


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--quick", action="store_true", help="fewer iterations (a smoke test)")
    ap.add_argument("--out", default=str(ROOT / "results" / "bench_codec.json"))
    a = ap.parse_args(argv)
    n = 300 if a.quick else 3000
    payloads = real_messages()
    headers = {name: header_of(p) for name, p in payloads.items()}
    rows: dict[str, dict[str, float]] = {}
    compiled: dict[str, tuple[Callable, Any]] = {}
    for name, payload in payloads.items():
        sch = codec.schema(name)
        fast = fastjsonschema.compile(sch.document)
        std = jsonschema.Draft202012Validator(sch.document)
        compiled[name] = (fast, std)
        h = headers[name]
        key = repr(h["arrays"])
        assert home_verdict(sch, h) and std.is_valid(h), name
        fast(h)
        rows[name] = {
            "decode": best_us(lambda: codec.decode(payload, name), n, a.repeat),
            "home": best_us(lambda: sch.validate(h, key), n, a.repeat),
            "home-full": best_us(lambda: sch._check(h, name), n, a.repeat),
            "fastjsonschema": best_us(lambda: fast(h), n, a.repeat),
            "jsonschema": best_us(lambda: std.is_valid(h), max(n // 10, 30), a.repeat),
        }
    verdicts = []
    for name, what, h in invalid_headers(headers):
        fast, std = compiled[name]
        try:
            fast(h)
            fast_rejects = False
        except fastjsonschema.JsonSchemaValueException:
            fast_rejects = True
        verdicts.append({"schema": name, "invalid": what, "home": not home_verdict(codec.schema(name), h),
                         "fastjsonschema": fast_rejects, "jsonschema": not std.is_valid(h)})

    cols = ["decode", "home", "home-full", "fastjsonschema", "jsonschema"]
    print(f"header validation, microseconds per message (best of {a.repeat} x {n}); python {platform.python_version()}, "
          f"fastjsonschema {fastjsonschema.VERSION}, jsonschema {version('jsonschema')}")
    print(f"{'message':<18}" + "".join(f"{c:>16}" for c in cols))
    for name, r in rows.items():
        print(f"{name:<18}" + "".join(f"{r[c]:>16.1f}" for c in cols))
    print("\nrejects the invalid header (True = rejected, as the codec must)")
    print(f"{'schema':<18}{'invalid':<34}{'home':>8}{'fastjsonschema':>16}{'jsonschema':>12}")
    for v in verdicts:
        print(f"{v['schema']:<18}{v['invalid']:<34}{v['home']!s:>8}{v['fastjsonschema']!s:>16}{v['jsonschema']!s:>12}")
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"config": vars(a), "iterations": n, "python": platform.python_version(),
                               "fastjsonschema": fastjsonschema.VERSION, "jsonschema": version("jsonschema"),
                               "microseconds": rows, "verdicts": verdicts}, indent=2))
    print(f"\nwrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
