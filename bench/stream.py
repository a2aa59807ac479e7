"""Benchmark: the state stream sim -> capture on loopback, and logging a feature field to Rerun.

For each state rate (default 100 Hz and 1 kHz) the sim and capture services run as separate
processes (peer mode, this process listening on a free loopback port, ``--rerun off``), the sim in
real time for ``--seconds`` of simulated time (``--max-time``). Reported per rate:

* messages lost: states the sim published (its final status) minus states capture received, and
  the gaps capture detected in the sequence numbers (goal: 0);
* latency publish -> capture receive (``time.time()`` at publish, in the state message, vs at the
  capture's zenoh callback; same host clock): median and p99 over every message;
* CPU per service: utime + stime from ``/proc/<pid>/stat`` over the streaming window, as a
  fraction of one core; and the achieved rate (states per wall second).

Side by side, in the same run: encoding + decoding one state with the binary codec vs a naive JSON
message of float lists (bytes and microseconds per message). Then the time to log one
10,000-point feature field (learned + ground truth) through ``services.common.viz`` to an
``.rrd`` file: the ``log_feature_field`` call alone, and with ``flush`` (until written).

Writes ``results/bench_stream.json`` (with its config) and prints a table.

    python bench/stream.py [--seconds 30] [--rates 100 1000] [--quick]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # services/ of this checkout

import numpy as np  # noqa: E402

from ferl.sim import Simulator  # noqa: E402
from services.common import codec, messages  # noqa: E402
from services.common.bus import Bus, BusConfig, loopback_endpoint  # noqa: E402
from services.common.supervisor import Collector, ServiceGroup, wait_until  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
CLK_TCK = os.sysconf("SC_CLK_TCK")


def cpu_seconds(pid: int) -> float | None:
    """utime + stime of a process (s), from /proc/<pid>/stat; None once it is gone."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except (FileNotFoundError, ProcessLookupError):
        return None
    return (int(fields[11]) + int(fields[12])) / CLK_TCK  # fields 14 and 15 of stat(5)


def run_stream(rate: float, seconds: float, recordings: Path) -> dict:
    """Stream ``seconds`` of simulated time at ``rate`` Hz from sim to capture; returns the figures."""
    ep = loopback_endpoint()
    session = f"bench-{int(rate)}"
    bus = Bus(BusConfig(listen=(ep,)), session, "bench")
    sim_status = Collector()
    bus.subscribe(bus.keys.status("sim"), "service-status", sim_status)
    common = ["--session", session, "--connect", ep, "--rerun", "off", "--recordings", str(recordings)]
    physics = max(500.0, rate)
    with ServiceGroup() as group:
        capture = group.start("capture", *common, "--instance", "capture-bench")
        if not bus.wait_for("capture", 60, instance="capture-bench"):
            raise RuntimeError(f"capture did not start:\n{capture.stderr()}")
        sim = group.start("sim", *common, "--instance", "sim-bench", "--rate", f"{rate:g}", "--physics-rate",
                          f"{physics:g}", "--max-time", f"{seconds:g}", "--wait-for", "capture")
        if not bus.wait_for("sim", 60, instance="sim-bench"):
            raise RuntimeError(f"sim did not start:\n{sim.stderr()}")
        t0 = time.perf_counter()
        cpu0 = {"sim": cpu_seconds(sim.pid), "capture": cpu_seconds(capture.pid)}
        last = (t0, dict(cpu0))
        while sim.running:  # sample until the sim exits on its own (--max-time)
            c = {"sim": cpu_seconds(sim.pid), "capture": cpu_seconds(capture.pid)}
            if c["sim"] is not None:
                last = (time.perf_counter(), c)
            time.sleep(0.2)
        rc = sim.wait(30)
        wall = last[0] - t0
        if not wait_until(lambda: sim_status.messages and sim_status.messages[-1].fields["state"] in ("stopped", "failed"), 10):
            raise RuntimeError("no final status from sim")
        published = int(sim_status.messages[-1].fields["counters"].get("published.state", 0))
        wait_until(lambda: bus.status("capture").get("counters", {}).get("received.state", 0) >= published, 30)
        time.sleep(0.6)  # one more info refresh of capture (every 0.5 s)
        st = bus.status("capture")
        cpu_capture_end = cpu_seconds(capture.pid)
        cap_wall = time.perf_counter() - t0
        counters, info = st.get("counters", {}), st.get("info", {})
    bus.close()
    received = int(counters.get("received.state", 0))
    lat = info.get("latency", {})
    return {
        "rate_hz": rate, "physics_rate_hz": physics, "sim_seconds": seconds, "sim_exit_code": rc,
        "published": published, "received": received, "lost": published - received,
        "gaps_detected": int(counters.get("gaps", 0)), "missing_in_gaps": int(counters.get("lost", 0)),
        "rejected": int(counters.get("rejected", 0)),
        "latency_ms": {"median": lat.get("median_ms"), "p99": lat.get("p99_ms"), "max": lat.get("max_ms"), "n": lat.get("n")},
        "wall_seconds": wall, "achieved_rate_hz": published / wall if wall > 0 else None,
        "cpu_fraction_of_one_core": {
            "sim": (last[1]["sim"] - cpu0["sim"]) / wall if wall > 0 else None,
            "capture": (cpu_capture_end - cpu0["capture"]) / cap_wall if cap_wall > 0 and cpu_capture_end is not None else None,
        },
    }


def codec_side_by_side(n: int = 2000) -> dict:
    """Binary codec vs a naive JSON message of float lists, for the state message."""
    s = Simulator().state()
    arrays = {"q": s.q, "dq": s.dq, "tau": s.tau, "tau_ext": s.tau_ext, "fingers": s.fingers, "rot": s.rot,
              "pos": s.pos, "objects": s.objects}

    def ours() -> int:
        p = messages.encode_state(s, 1, "sim")
        codec.decode(p, "state")
        return len(p)

    def naive() -> int:
        p = json.dumps({"schema": "state", "version": "1.0", "seq": 1, "sim_time": s.time,
                        **{k: np.asarray(v).tolist() for k, v in arrays.items()}}).encode()
        d = json.loads(p)
        {k: np.asarray(d[k]) for k in arrays}
        return len(p)

    out = {}
    for name, fn in (("binary_codec", ours), ("naive_json_lists", naive)):
        size = fn()
        t = time.perf_counter()
        for _ in range(n):
            fn()
        out[name] = {"bytes": size, "encode_decode_us": (time.perf_counter() - t) / n * 1e6}
    return out


def rerun_field(repeats: int = 5) -> dict:
    """Time to log one 10,000-point feature field (learned + ground truth) to an .rrd via viz."""
    from ferl.features.ground_truth import ground_truth
    from ferl.world.sampling import test_states
    from services.common import viz as vizmod

    states = test_states(10000, seed=0)
    points = states[:, 88:91]
    gt = ground_truth("laptop", states, normalised=True)
    values = gt + np.random.default_rng(0).normal(scale=0.05, size=gt.shape)
    with tempfile.TemporaryDirectory() as d:
        v = vizmod.init_rerun("bench", "bench-rerun", "save", d)
        call, total = [], []
        for i in range(repeats):
            t = time.perf_counter()
            v.log_feature_field("laptop", points, values, gt, train_iter=i)
            t1 = time.perf_counter()
            v.flush()
            call.append(t1 - t)
            total.append(time.perf_counter() - t)
        v.close()
        size = sum(p.stat().st_size for p in Path(d).rglob("*.rrd"))
    return {"points": len(points), "repeats": repeats, "log_call_ms": {"first": call[0] * 1e3, "median": statistics.median(call) * 1e3},
            "log_and_flush_ms": {"first": total[0] * 1e3, "median": statistics.median(total) * 1e3},
            "rrd_bytes": size}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seconds", type=float, default=30.0, help="simulated seconds per rate (real time)")
    p.add_argument("--rates", type=float, nargs="+", default=[100.0, 1000.0])
    p.add_argument("--quick", action="store_true", help="3 s per rate")
    p.add_argument("--out", default=str(ROOT / "results" / "bench_stream.json"))
    args = p.parse_args(argv)
    seconds = 3.0 if args.quick else args.seconds
    config = {"seconds": seconds, "rates": args.rates, "mode": "peer, loopback tcp, CongestionControl.BLOCK, reliable",
              "sim": "real time", "capture": "automatic segmentation on, --rerun off"}
    results: dict = {"config": config, "machine": {"python": platform.python_version(), "cpus": os.cpu_count(),
                                                  "platform": platform.platform(), "loadavg_before": os.getloadavg()}}
    with tempfile.TemporaryDirectory() as rec:
        stream = {}
        for rate in args.rates:
            print(f"streaming {seconds:g} s at {rate:g} Hz ...", file=sys.stderr, flush=True)
            stream[f"{rate:g}"] = run_stream(rate, seconds, Path(rec))
        results["stream"] = stream
    print("codec side by side ...", file=sys.stderr, flush=True)
    results["codec_state_message"] = codec_side_by_side()
    print("rerun feature field ...", file=sys.stderr, flush=True)
    try:
        results["rerun_feature_field"] = rerun_field()
    except ImportError as exc:
        results["rerun_feature_field"] = {"error": f"services.common.viz unavailable: {exc}"}
    results["machine"]["loadavg_after"] = os.getloadavg()
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(results, indent=2) + "\n")
    print(f"{'rate':>6} {'published':>9} {'lost':>5} {'gaps':>5} {'lat med ms':>10} {'lat p99 ms':>10} "
          f"{'achieved Hz':>11} {'cpu sim':>8} {'cpu capture':>11}")
    for r in results["stream"].values():
        c = r["cpu_fraction_of_one_core"]
        print(f"{r['rate_hz']:>6g} {r['published']:>9} {r['lost']:>5} {r['gaps_detected']:>5} "
              f"{r['latency_ms']['median']:>10.3f} {r['latency_ms']['p99']:>10.3f} {r['achieved_rate_hz']:>11.1f} "
              f"{c['sim']:>8.1%} {c['capture']:>11.1%}")
    for name, r in results["codec_state_message"].items():
        print(f"state message, {name}: {r['bytes']} bytes, {r['encode_decode_us']:.1f} us encode+decode")
    rf = results["rerun_feature_field"]
    if "error" not in rf:
        print(f"rerun: 10,000-point feature field: log call {rf['log_call_ms']['median']:.1f} ms, "
              f"with flush {rf['log_and_flush_ms']['median']:.1f} ms (median of {rf['repeats']})")
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
