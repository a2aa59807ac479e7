"""Benchmark: the session recorder against the real sim on loopback, and what a SIGKILL loses.

1. **Throughput**, per state rate (default 100 Hz and 1 kHz): recorder and sim as separate
   processes (peer mode, this process listening, ``--rerun off``), the sim in real time for
   ``--seconds`` of simulated time. Reported: states the sim published (its final status) and
   states in the closed ``session.mcap`` (lost = the difference; the sequence numbers in the file
   are checked for holes), achieved rate (the sim's own simulated/wall time ratio), file bytes per second, the recorder's CPU (utime + stime
   from ``/proc``, fraction of one core), its queue's high-water mark, the sim's overruns; beside
   them the same sim run alone (no recorder), for its achieved rate and overruns.
2. **Loss on SIGKILL**: one sim at ``--kill-rate`` Hz; ``--kills`` times a recorder is started (its
   own recordings folder), killed with SIGKILL after a random 1-4 s, and its cut file read back
   with :func:`services.session.reader.open_recording` (``allow_cut``). Loss = states this
   process had received from the sim when it sent the kill minus states in the file (all from the
   first one on, no holes), in messages and in seconds of stream, against the chunk period.
3. **Side by side, in this process**: the per-message cost and size of the recorder's writer
   (decode, JSON record with the values, byte-exact round-trip check, zstd chunks) against a naive
   writer that stores the raw frames (no decode, no JSON: not readable by standard tools).

Writes ``results/bench_recorder.json`` and prints the tables.

    python bench/recorder.py [--seconds 20] [--rates 100 1000] [--kills 20] [--quick]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import random
import signal
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from mcap.writer import CompressionType, Writer  # noqa: E402

from bench.stream import cpu_seconds  # noqa: E402
from ferl.sim import Simulator  # noqa: E402
from services.common import messages  # noqa: E402
from services.common.bus import Bus, BusConfig, loopback_endpoint  # noqa: E402
from services.common.supervisor import Collector, ServiceGroup, wait_until  # noqa: E402
from services.recorder.writer import SessionWriter, WriterConfig  # noqa: E402
from services.session.reader import open_recording  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def state_seqs(path: Path) -> list[int]:
    rec = open_recording(path, allow_cut=True)
    return [e.record()["fields"]["seq"] for e in rec.entries() if e.schema == "state"]


def sim_alone(rate: float, seconds: float, root: Path) -> dict:
    """The same sim run without a recorder (the baseline of its achieved rate and overruns)."""
    ep = loopback_endpoint()
    session = f"bench-alone-{int(rate)}"
    bus = Bus(BusConfig(listen=(ep,)), session, "bench")
    sim_status = Collector()
    bus.subscribe(bus.keys.status("sim"), "service-status", sim_status)
    with ServiceGroup() as group:
        sim = group.start("sim", "--session", session, "--connect", ep, "--rerun", "off", "--recordings", str(root),
                          "--rate", f"{rate:g}", "--physics-rate", f"{max(500.0, rate):g}", "--max-time", f"{seconds:g}")
        if not bus.wait_for("sim", 60):
            raise RuntimeError(f"sim did not start:\n{sim.stderr()}")
        t0 = time.perf_counter()
        cpu0 = cpu_seconds(sim.pid)
        cpu = cpu0
        while sim.running:
            cpu = cpu_seconds(sim.pid) or cpu
            time.sleep(0.2)
        wall = time.perf_counter() - t0
        sim.wait(30)
        wait_until(lambda: sim_status.messages and sim_status.messages[-1].fields["state"] in ("stopped", "failed"), 10)
        final = sim_status.messages[-1].fields
    bus.close()
    published = int(final["counters"].get("published.state", 0))
    return {"rate_hz": rate, "published": published, "achieved_rate_hz": rate * final["info"]["speed"],
            "sim_overruns": int(final["counters"].get("overruns", 0)), "cpu_sim": (cpu - cpu0) / wall}


def run_rate(rate: float, seconds: float, root: Path, chunk: float) -> dict:
    """Record ``seconds`` of the sim at ``rate`` Hz; returns the figures."""
    ep = loopback_endpoint()
    session = f"bench-rec-{int(rate)}"
    bus = Bus(BusConfig(listen=(ep,)), session, "bench")
    sim_status = Collector()
    bus.subscribe(bus.keys.status("sim"), "service-status", sim_status)
    common = ["--session", session, "--connect", ep, "--rerun", "off", "--recordings", str(root)]
    with ServiceGroup() as group:
        rec = group.start("recorder", *common, "--instance", "rec-bench", "--chunk-seconds", f"{chunk:g}")
        if not bus.wait_for("recorder", 60, instance="rec-bench"):
            raise RuntimeError(f"recorder did not start:\n{rec.stderr()}")
        sim = group.start("sim", *common, "--instance", "sim-bench", "--rate", f"{rate:g}", "--physics-rate",
                          f"{max(500.0, rate):g}", "--max-time", f"{seconds:g}", "--wait-for", "recorder")
        if not bus.wait_for("sim", 60, instance="sim-bench"):
            raise RuntimeError(f"sim did not start:\n{sim.stderr()}")
        t0 = time.perf_counter()
        cpu0 = cpu_seconds(rec.pid)
        while sim.running:
            time.sleep(0.2)
        wall = time.perf_counter() - t0
        sim.wait(30)
        if not wait_until(lambda: sim_status.messages and sim_status.messages[-1].fields["state"] in ("stopped", "failed"), 10):
            raise RuntimeError("no final status from sim")
        final = sim_status.messages[-1].fields
        published = int(final["counters"].get("published.state", 0))
        wait_until(lambda: bus.status("recorder").get("counters", {}).get("recorded", 0) >= published, 30)
        st = bus.status("recorder")
        cpu = (cpu_seconds(rec.pid) - cpu0) / wall
        rec.signal(signal.SIGINT)
        rc = rec.wait(60)
    bus.close()
    path = root / session / "session.mcap"
    seqs = state_seqs(path)
    size = path.stat().st_size
    return {"rate_hz": rate, "sim_seconds": seconds, "wall_seconds": wall, "published": published, "recorded": len(seqs),
            "lost": published - len(seqs), "holes": int(seqs != list(range(len(seqs)))), "recorder_exit_code": rc,
            "achieved_rate_hz": rate * final["info"]["speed"], "file_bytes": size, "bytes_per_second": size / seconds,
            "bytes_per_state": size / max(len(seqs), 1), "cpu_recorder": cpu,
            "queue_high": st.get("info", {}).get("queue_high"), "dropped": st.get("counters", {}).get("dropped", 0),
            "sim_overruns": int(final["counters"].get("overruns", 0))}


def run_kills(rate: float, kills: int, root: Path, chunk: float, seed: int) -> dict:
    """``kills`` recorders SIGKILLed at random moments while the sim streams at ``rate`` Hz."""
    rng = random.Random(seed)
    ep = loopback_endpoint()
    session = f"bench-kill-{int(rate)}"
    bus = Bus(BusConfig(listen=(ep,)), session, "bench")
    states = Collector()
    bus.subscribe(bus.keys.sim_state, "state", states)
    common = ["--session", session, "--connect", ep, "--rerun", "off"]
    out = []
    with ServiceGroup() as group:
        sim = group.start("sim", *common, "--recordings", str(root / "sim"), "--rate", f"{rate:g}",
                          "--physics-rate", f"{max(500.0, rate):g}")
        if not bus.wait_for("sim", 60):
            raise RuntimeError(f"sim did not start:\n{sim.stderr()}")
        for i in range(kills):
            folder = root / f"kill-{i:03d}"
            instance = f"rec-kill-{i}"
            rec = group.start("recorder", *common, "--recordings", str(folder), "--instance", instance,
                              "--chunk-seconds", f"{chunk:g}")
            if not bus.wait_for("recorder", 60, instance=instance):
                raise RuntimeError(f"recorder did not start:\n{rec.stderr()}")
            time.sleep(rng.uniform(1.0, 4.0))
            seq_at_kill = states.messages[-1].fields["seq"]
            rec.kill()
            seqs = state_seqs(folder / session / "session.mcap")
            contiguous = bool(seqs) and seqs == list(range(seqs[0], seqs[0] + len(seqs)))
            lost = seq_at_kill - (seqs[-1] if seqs else seq_at_kill)
            out.append({"kill": i, "recorded": len(seqs), "contiguous": contiguous, "lost_messages": lost,
                        "lost_seconds": lost / rate})
            print(f"  kill {i + 1}/{kills}: {len(seqs)} states kept, lost {lost} ({lost / rate:.3f} s)",
                  file=sys.stderr, flush=True)
    bus.close()
    worst = max(out, key=lambda r: r["lost_messages"])
    return {"rate_hz": rate, "kills": kills, "chunk_seconds": chunk, "all_contiguous": all(r["contiguous"] for r in out),
            "worst_lost_messages": worst["lost_messages"], "worst_lost_seconds": worst["lost_seconds"],
            "mean_lost_seconds": sum(r["lost_seconds"] for r in out) / len(out), "runs": out}


def writers_side_by_side(n: int = 5000) -> dict:
    """Per-message cost and size: the recorder's writer vs a naive raw-frame MCAP writer."""
    sim = Simulator()
    frames = []
    for i in range(n):
        sim.step(1)
        frames.append(messages.encode_state(sim.state(), i, "sim-bench", rate=1000.0, physics_rate=1000.0))
    out = {}
    with tempfile.TemporaryDirectory() as d:
        w = SessionWriter(Path(d) / "ours.mcap", "b", WriterConfig(fsync=False))
        t = time.perf_counter()
        for i, f in enumerate(frames):
            w.write_frame("ferl/b/sim/state", f, i * 1_000_000)
            if w.due() is not None and w.due() <= 0:
                w.flush()
        w.close()
        out["recorder_json_records"] = {"us_per_message": (time.perf_counter() - t) / n * 1e6,
                                        "bytes_per_message": (Path(d) / "ours.mcap").stat().st_size / n}
        with open(Path(d) / "naive.mcap", "wb") as fh:
            t = time.perf_counter()
            m = Writer(fh, compression=CompressionType.ZSTD)
            m.start(profile="raw", library="bench")
            cid = m.register_channel("ferl/b/sim/state", "ferl-frame", 0)
            for i, f in enumerate(frames):
                m.add_message(cid, log_time=i * 1_000_000, data=f, publish_time=i * 1_000_000)
            m.finish()
            out["naive_raw_frames"] = {"us_per_message": (time.perf_counter() - t) / n * 1e6,
                                       "bytes_per_message": (Path(d) / "naive.mcap").stat().st_size / n}
    out["raw_frame_bytes"] = len(frames[0])
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seconds", type=float, default=20.0, help="simulated seconds per rate (real time)")
    p.add_argument("--rates", type=float, nargs="+", default=[100.0, 1000.0])
    p.add_argument("--kills", type=int, default=20)
    p.add_argument("--kill-rate", type=float, default=1000.0)
    p.add_argument("--chunk-seconds", type=float, default=WriterConfig().chunk_seconds)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--quick", action="store_true", help="5 s per rate, 5 kills")
    p.add_argument("--out", default=str(ROOT / "results" / "bench_recorder.json"))
    args = p.parse_args(argv)
    seconds, kills = (5.0, 5) if args.quick else (args.seconds, args.kills)
    results: dict = {"config": {"seconds": seconds, "rates": args.rates, "kills": kills, "kill_rate": args.kill_rate,
                                "chunk_seconds": args.chunk_seconds, "seed": args.seed,
                                "mode": "peer, loopback tcp", "sim": "real time", "recorder": "zstd, fsync per chunk"},
                     "machine": {"python": platform.python_version(), "cpus": os.cpu_count(),
                                 "platform": platform.platform(), "loadavg_before": os.getloadavg()}}
    with tempfile.TemporaryDirectory() as d:
        results["throughput"] = {}
        for rate in args.rates:
            print(f"recording {seconds:g} s at {rate:g} Hz ...", file=sys.stderr, flush=True)
            results["throughput"][f"{rate:g}"] = run_rate(rate, seconds, Path(d) / f"rate-{int(rate)}", args.chunk_seconds)
            results["throughput"][f"{rate:g}"]["sim_without_recorder"] = sim_alone(rate, seconds, Path(d) / "alone")
        print(f"{kills} random SIGKILLs at {args.kill_rate:g} Hz ...", file=sys.stderr, flush=True)
        results["kills"] = run_kills(args.kill_rate, kills, Path(d) / "kills", args.chunk_seconds, args.seed)
    print("writers side by side ...", file=sys.stderr, flush=True)
    results["writers"] = writers_side_by_side()
    results["machine"]["loadavg_after"] = os.getloadavg()
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(results, indent=2) + "\n")
    print("| rate | published | recorded | lost | achieved Hz (sim alone) | file bytes/s | bytes/state | recorder CPU "
          "| queue high | sim overruns (alone) |")
    print("|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for r in results["throughput"].values():
        a = r["sim_without_recorder"]
        print(f"| {r['rate_hz']:g} Hz | {r['published']} | {r['recorded']} | {r['lost']} | {r['achieved_rate_hz']:.1f} "
              f"({a['achieved_rate_hz']:.1f}) | {r['bytes_per_second'] / 1e3:.0f} kB/s | {r['bytes_per_state']:.0f} | "
              f"{r['cpu_recorder']:.1%} | {r['queue_high']} | {r['sim_overruns']} ({a['sim_overruns']}) |")
    k = results["kills"]
    print(f"\nSIGKILL x {k['kills']} at {k['rate_hz']:g} Hz (chunk period {k['chunk_seconds']:g} s): worst loss "
          f"{k['worst_lost_messages']} messages = {k['worst_lost_seconds']:.3f} s of stream, mean "
          f"{k['mean_lost_seconds']:.3f} s; every file readable from its first state with no holes: {k['all_contiguous']}")
    w = results["writers"]
    print(f"\nper state message (raw frame {w['raw_frame_bytes']} bytes): recorder (JSON records, exact-replay check, zstd) "
          f"{w['recorder_json_records']['us_per_message']:.0f} us, {w['recorder_json_records']['bytes_per_message']:.0f} bytes "
          f"in the file; naive raw frames (zstd, unreadable without ferl) {w['naive_raw_frames']['us_per_message']:.0f} us, "
          f"{w['naive_raw_frames']['bytes_per_message']:.0f} bytes")
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
