"""Benchmark: the session recorder, its cost beside a plain MCAP writer, its limits, floods and a soak.

Parts (``--parts``, default all but ``soak``), each a real recorder process on loopback zenoh:

1. ``writers``: in this process, on the same 20,000 real state frames: the recorder's writer
   (check, CDR + JointState, ``McapFile``, zstd chunks) per message beside ``mcap``'s own
   ``Writer`` storing the raw frames (the plain writer: no check, not readable without ferl) and
   beside ``mcap``'s ``Writer`` fed the recorder's own messages (what the fast file path saves).
2. ``stream``: a publisher process puts pre-encoded state frames (BLOCK, so the bus itself drops
   nothing) at each ``--rates`` for ``--seconds``; the recorder's CPU (utime + stime from
   ``/proc``) per message and as a fraction of a core, states in the closed file (lost = put -
   recorded; holes in ``seq`` checked), bytes per message. ``10000`` Hz runs ``--seconds-10k``.
3. ``max``: rising rates until the first that loses a state: the highest rate with zero loss.
4. ``kills``: SIGKILLs at random moments at 1 kHz (the sim): what a kill loses, against the chunk period.
5. ``flood``: the sim at 100 Hz recorded while a peer puts 66,000 small valid messages on distinct
   keys, then 120 undecodable 8 MiB frames: the recorder's RSS before / peak / after, that it is
   alive, that the sim's states went on being recorded (none lost in the file), the drops counted.
6. ``soak`` (``--soak-minutes``): sim (1 kHz, ``--rerun save``), capture and recorder for that long
   with log splits and a disk budget: every service's RSS over time (first vs last minute), the
   session folder's size, states lost.

Writes ``results/bench_recorder.json`` and prints the tables.

    python bench/recorder.py [--parts writers stream max kills flood] [--rates 1000 10000] [--quick]
    python bench/recorder.py --parts soak --soak-minutes 20
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import random
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import orjson  # noqa: E402
from mcap.writer import CompressionType, Writer  # noqa: E402

from bench.stream import cpu_seconds  # noqa: E402
from ferl.sim import Simulator  # noqa: E402
from services.common import messages  # noqa: E402
from services.common import recording as R  # noqa: E402
from services.common.bus import Bus, BusConfig, loopback_endpoint  # noqa: E402
from services.common.supervisor import Collector, ServiceGroup, wait_until  # noqa: E402
from services.recorder.writer import SessionWriter, WriterConfig  # noqa: E402
from services.session.reader import open_session  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
SEQ0 = 1_000_000
"""Publisher frames number their states from here (7 digits each: one template, patched in place)."""


def rss_mb(pid: int) -> float | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except OSError:
        return None
    return None


def state_seqs(session_dir: Path) -> list[int]:
    """``seq`` of every recorded state (from the CDR header, no frame rebuilt)."""
    rec = open_session(session_dir, allow_cut=True)
    k = R.kind("state")
    return [orjson.loads(R.decode_cdr(k, e.data)[2])["fields"]["seq"] for e in rec.entries(["/sim/state"])]


def state_frames(n: int, seq0: int = 0) -> list[bytes]:
    sim = Simulator()
    out = []
    for i in range(n):
        sim.step(1)
        out.append(messages.encode_state(sim.state(), seq0 + i, "sim-bench", rate=1000.0, physics_rate=1000.0,
                                         boot="0123abcd"))
    return out


# --- 1. writers ------------------------------------------------------------------------------------
def writers_side_by_side(n: int = 20_000) -> dict:
    frames = state_frames(n)
    out = {"raw_frame_bytes": len(frames[0]), "messages": n}
    with tempfile.TemporaryDirectory() as d:
        w = SessionWriter(Path(d) / "ours", "b", WriterConfig(fsync=False))
        t = time.process_time()
        for i, f in enumerate(frames):
            w.write_frame("ferl/b/sim/state", f, i * 1_000_000, i * 1_000_000)
            if w.due() is not None and w.due() <= 0:
                w.flush()
        w.close()
        cpu = time.process_time() - t
        size = sum(p.stat().st_size for p in (Path(d) / "ours").glob("*.mcap"))
        out["recorder_writer"] = {"us_per_message": cpu / n * 1e6, "bytes_per_message": size / n}
        ours = [(e.topic, e.data) for e in open_session(Path(d) / "ours").entries()]
        for name, data in (("plain_writer_raw_frames", [("/sim/state", f) for f in frames]),
                           ("plain_writer_recorder_messages", ours)):
            with open(Path(d) / f"{name}.mcap", "wb") as fh:
                t = time.process_time()
                m = Writer(fh, compression=CompressionType.ZSTD)
                m.start(profile="raw", library="bench")
                cids = {}
                for i, (topic, payload) in enumerate(data):
                    cid = cids.get(topic)
                    if cid is None:
                        cid = cids[topic] = m.register_channel(topic, "raw", 0)
                    m.add_message(cid, log_time=i * 1_000_000, data=payload, publish_time=i * 1_000_000)
                m.finish()
                cpu = time.process_time() - t
            out[name] = {"us_per_message": cpu / n * 1e6, "bytes_per_message": (Path(d) / f"{name}.mcap").stat().st_size / n}
    return out


# --- 2./3. stream ----------------------------------------------------------------------------------
def publish(endpoint: str, session: str, rate: float, seconds: float) -> None:
    """(Child process) put ``rate * seconds`` state frames at ``rate`` Hz, BLOCK; prints how many."""
    import zenoh

    template = state_frames(1, SEQ0)[0]
    at = template.index(b'"seq":%d' % SEQ0) + 6
    bus = Bus(BusConfig(connect=(endpoint,)), session, "bench-pub")
    pub = bus.zenoh.declare_publisher(bus.keys.sim_state, congestion_control=zenoh.CongestionControl.BLOCK)
    print("ready", flush=True)
    sys.stdin.readline()
    burst = rate <= 0  # as fast as the bus takes them (BLOCK): ``seconds`` is then the number of frames / 1000
    n = int(seconds * 1000) if burst else int(rate * seconds)
    frames = [template[:at] + b"%07d" % (SEQ0 + i) + template[at + 7:] for i in range(n)] if burst else None
    period = 1.0 / rate if not burst else 0.0
    t0 = time.perf_counter()
    for i in range(n):
        if burst:
            pub.put(frames[i])
            continue
        delay = t0 + i * period - time.perf_counter()
        if delay > 0.0005:
            time.sleep(delay - 0.0003)
        pub.put(template[:at] + b"%07d" % (SEQ0 + i) + template[at + 7:])
    wall = time.perf_counter() - t0
    print(json.dumps({"put": n, "wall_s": wall}), flush=True)
    time.sleep(0.5)
    bus.close()


def run_stream(rate: float, seconds: float, root: Path) -> dict:
    """The recorder fed ``rate`` Hz of states for ``seconds`` (``rate`` 0: a burst of ``seconds * 1000``
    frames put as fast as the bus takes them)."""
    ep = loopback_endpoint()
    session = f"bench-stream-{int(rate)}" if rate > 0 else "bench-burst"
    bus = Bus(BusConfig(listen=(ep,)), session, "bench")
    with ServiceGroup() as group:
        rec = group.start("recorder", "--session", session, "--connect", ep, "--rerun", "off", "--recordings",
                          str(root), "--instance", "rec-bench")
        if not bus.wait_for("recorder", 60, instance="rec-bench"):
            raise RuntimeError(f"recorder did not start:\n{rec.stderr()}")
        pub = subprocess.Popen([sys.executable, __file__, "--publish", ep, session, str(rate), str(seconds)],
                               stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, cwd=ROOT)
        assert pub.stdout.readline().strip() == "ready"
        time.sleep(1.0)
        cpu0, t0 = cpu_seconds(rec.pid), time.perf_counter()
        pub.stdin.write("go\n")
        pub.stdin.flush()
        done = json.loads(pub.stdout.readline())
        put = done["put"]
        wait_until(lambda: bus.status("recorder").get("counters", {}).get("recorded", 0)
                   + bus.status("recorder").get("counters", {}).get("dropped", 0) >= put, 30)
        cpu, wall = cpu_seconds(rec.pid) - cpu0, time.perf_counter() - t0
        st = bus.status("recorder")
        pub.wait(30)
        rec.signal(signal.SIGINT)
        rc = rec.wait(120)
    bus.close()
    seqs = state_seqs(root / session)
    size = sum(p.stat().st_size for _, p in R.split_files(root / session))
    return {"rate_hz": rate, "seconds": done["wall_s"] if rate <= 0 else seconds, "put": put, "publisher_wall_s": done["wall_s"],
            "achieved_rate_hz": put / done["wall_s"], "recorded": len(seqs), "lost": put - len(seqs),
            "holes": int(seqs != list(range(SEQ0, SEQ0 + len(seqs)))), "recorder_exit_code": rc,
            "recorder_cpu_us_per_message": cpu / put * 1e6, "recorder_cpu_fraction": cpu / wall,
            "bytes_per_state": size / max(len(seqs), 1), "dropped": st.get("counters", {}).get("dropped", 0),
            "queue_high": st.get("info", {}).get("queue_high"), "queue_high_bytes": st.get("info", {}).get("queue_high_bytes")}


# --- 4. kills --------------------------------------------------------------------------------------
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
            seqs = state_seqs(folder / session)
            contiguous = bool(seqs) and seqs == list(range(seqs[0], seqs[0] + len(seqs)))
            lost = seq_at_kill - (seqs[-1] if seqs else seq_at_kill)
            out.append({"kill": i, "recorded": len(seqs), "contiguous": contiguous, "lost_messages": lost,
                        "lost_seconds": lost / rate})
            print(f"  kill {i + 1}/{kills}: {len(seqs)} states kept, lost {lost} ({lost / rate:.3f} s)",
                  file=sys.stderr, flush=True)
            time.sleep(0.5)  # the killed recorder's liveliness token goes before the next one starts
    bus.close()
    worst = max(out, key=lambda r: r["lost_messages"])
    return {"rate_hz": rate, "kills": kills, "chunk_seconds": chunk, "all_contiguous": all(r["contiguous"] for r in out),
            "worst_lost_messages": worst["lost_messages"], "worst_lost_seconds": worst["lost_seconds"],
            "mean_lost_seconds": sum(r["lost_seconds"] for r in out) / len(out), "runs": out}


# --- 5. flood --------------------------------------------------------------------------------------
def run_flood(root: Path, keys: int = 66_000, big: int = 120, big_mib: int = 8) -> dict:
    import zenoh

    from services.common import codec

    ep = loopback_endpoint()
    session = "bench-flood"
    bus = Bus(BusConfig(listen=(ep,)), session, "flooder")
    common = ["--session", session, "--connect", ep, "--rerun", "off", "--recordings", str(root), "--status-period", "0.5"]
    small = codec.encode("capture-command", {"action": "stop", "id": 1})
    junk = os.urandom(big_mib << 20)
    rss: list[tuple[float, float]] = []
    with ServiceGroup() as group:
        rec = group.start("recorder", *common, "--instance", "rec-flood")
        assert bus.wait_for("recorder", 60, instance="rec-flood"), rec.stderr()
        group.start("sim", *common, "--rate", "100", "--wait-for", "recorder")
        assert bus.wait_for("sim", 60)
        time.sleep(2.0)
        t0 = time.perf_counter()
        before = rss_mb(rec.pid)

        def sample() -> None:
            rss.append((time.perf_counter() - t0, rss_mb(rec.pid) or 0.0))

        pub_opts = dict(congestion_control=zenoh.CongestionControl.BLOCK)
        for i in range(keys):
            bus.zenoh.put(f"ferl/{session}/flood/k{i}", small, **pub_opts)
            if i % 2000 == 0:
                sample()
        keys_s = time.perf_counter() - t0
        for i in range(big):
            bus.zenoh.put(f"ferl/{session}/capture/cmd", junk, **pub_opts)
            if i % 5 == 0:
                sample()
        flood_s = time.perf_counter() - t0
        for _ in range(20):
            time.sleep(0.5)
            sample()
        alive = rec.running
        st = bus.status("recorder")
        after = rss_mb(rec.pid)
        codes = group.interrupt(60)
    bus.close()
    seqs = state_seqs(root / session)
    rec_dir = open_session(root / session)
    drops = [e.record() for e in rec_dir.entries([R.DROPPED])]
    events = [e.record() for e in rec_dir.entries([R.EVENTS])]
    quarantined = [e.record() for e in rec_dir.entries([R.QUARANTINE])]
    return {"keys": keys, "big_frames": big, "big_mib": big_mib, "keys_put_s": keys_s, "flood_s": flood_s,
            "recorder_alive_after": alive, "rss_before_mb": before, "rss_peak_mb": max(r for _, r in rss),
            "rss_after_mb": after, "rss_samples": rss, "exit_codes": codes,
            "states_recorded": len(seqs), "states_contiguous": bool(seqs) and seqs == list(range(seqs[0], seqs[0] + len(seqs))),
            "dropped_counter": st.get("counters", {}).get("dropped", 0),
            "dropped_by_reason": {r: sum(d["count"] for d in drops if d["reason"] == r) for r in {d["reason"] for d in drops}},
            "limit_events": [e for e in events if e.get("event") == "limit"],
            "quarantined": len(quarantined), "quarantined_with_bytes": sum("frame_base64" in q for q in quarantined),
            "channels": st.get("info", {}).get("channels")}


# --- 6. soak ---------------------------------------------------------------------------------------
def run_soak(root: Path, minutes: float, split_bytes: int, budget_bytes: int) -> dict:
    ep = loopback_endpoint()
    session = "bench-soak"
    bus = Bus(BusConfig(listen=(ep,)), session, "bench")
    sim_status = Collector()
    bus.subscribe(bus.keys.status("sim"), "service-status", sim_status)
    common = ["--session", session, "--connect", ep, "--recordings", str(root), "--status-period", "1"]
    samples = []
    seconds = minutes * 60
    with ServiceGroup() as group:
        procs = {"recorder": group.start("recorder", *common, "--rerun", "off", "--split-bytes", str(split_bytes),
                                         "--budget-bytes", str(budget_bytes))}
        assert bus.wait_for("recorder", 60)
        procs["capture"] = group.start("capture", *common, "--rerun", "off", "--feature", "table")
        assert bus.wait_for("capture", 60)
        procs["sim"] = group.start("sim", *common, "--rerun", "save", "--rerun-split-bytes", str(split_bytes // 4),
                                   "--rerun-budget-bytes", str(budget_bytes // 4), "--rate", "1000",
                                   "--physics-rate", "1000", "--max-time", f"{seconds:g}", "--wait-for", "recorder",
                                   "--wait-for", "capture")
        assert bus.wait_for("sim", 60)
        t0 = time.perf_counter()
        while procs["sim"].running:
            disk = sum(p.stat().st_size for p in (root / session).rglob("*") if p.is_file())
            samples.append({"t": time.perf_counter() - t0, "disk_mb": disk / 1e6,
                            **{f"rss_{n}_mb": rss_mb(p.pid) for n, p in procs.items()}})
            print(f"  soak {samples[-1]['t'] / 60:.1f} min: " + ", ".join(f"{k} {v:.0f}" for k, v in samples[-1].items()
                                                                      if k != "t" and v is not None),
                  file=sys.stderr, flush=True)
            time.sleep(10)
        wall = time.perf_counter() - t0
        procs["sim"].wait(60)
        wait_until(lambda: sim_status.messages and sim_status.messages[-1].fields["state"] in ("stopped", "failed"), 10)
        published = int(sim_status.messages[-1].fields["counters"].get("published.state", 0))
        wait_until(lambda: bus.status("recorder").get("counters", {}).get("recorded", 0) >= published, 60)
        st = bus.status("recorder")
        codes = group.interrupt(120)
    bus.close()
    seqs = state_seqs(root / session)
    splits = R.split_files(root / session)
    first = [s for s in samples if s["t"] <= 60]
    last = [s for s in samples if s["t"] >= wall - 60]
    rss = {n: {"first_minute_mb": max(s[f"rss_{n}_mb"] or 0 for s in first), "last_minute_mb": max(s[f"rss_{n}_mb"] or 0 for s in last)}
           for n in procs}
    return {"minutes": minutes, "wall_s": wall, "published": published, "recorded_in_kept_splits": len(seqs),
            "first_kept_seq": seqs[0] if seqs else None, "lost_in_kept_splits": (published - seqs[0] - len(seqs)) if seqs else None,
            "contiguous": bool(seqs) and seqs == list(range(seqs[0], seqs[0] + len(seqs))),
            "recorder_dropped": st.get("counters", {}).get("dropped", 0), "splits_kept": [p.name for _, p in splits],
            "splits_removed": st.get("info", {}).get("splits_removed"), "split_bytes": split_bytes,
            "budget_bytes": budget_bytes, "disk_mb_max": max(s["disk_mb"] for s in samples),
            "rss": rss, "samples": samples, "exit_codes": codes}


def main(argv: list[str] | None = None) -> int:
    if argv is None and len(sys.argv) > 1 and sys.argv[1] == "--publish":
        ep, session, rate, seconds = sys.argv[2:6]
        publish(ep, session, float(rate), float(seconds))
        return 0
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--parts", nargs="+", default=["writers", "burst", "stream", "max", "kills", "flood"],
                   choices=("writers", "burst", "stream", "max", "kills", "flood", "soak"))
    p.add_argument("--burst", type=int, default=20_000, help="frames of the burst (put as fast as the bus takes them)")
    p.add_argument("--rates", type=float, nargs="+", default=[1000.0, 10000.0])
    p.add_argument("--seconds", type=float, default=20.0, help="seconds of stream per rate")
    p.add_argument("--seconds-10k", type=float, default=30.0, help="seconds of stream at 10 kHz")
    p.add_argument("--max-rates", type=float, nargs="+", default=[10000.0, 15000.0, 20000.0, 25000.0, 30000.0, 40000.0])
    p.add_argument("--kills", type=int, default=20)
    p.add_argument("--kill-rate", type=float, default=1000.0)
    p.add_argument("--chunk-seconds", type=float, default=WriterConfig().chunk_seconds)
    p.add_argument("--soak-minutes", type=float, default=20.0)
    p.add_argument("--soak-split-bytes", type=int, default=50_000_000)
    p.add_argument("--soak-budget-bytes", type=int, default=200_000_000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--quick", action="store_true", help="5 s per rate, 5 kills, a 10,000-key flood, a 2-minute soak")
    p.add_argument("--out", default=str(ROOT / "results" / "bench_recorder.json"))
    args = p.parse_args(argv)
    if args.quick:
        args.seconds, args.seconds_10k, args.kills, args.soak_minutes = 5.0, 5.0, 5, 2.0
    out = Path(args.out)
    results: dict = json.loads(out.read_text()) if out.exists() else {}
    results.setdefault("machine", {}).update(python=platform.python_version(), cpus=os.cpu_count(),
                                             platform=platform.platform(), loadavg_before=os.getloadavg())
    results["config"] = {k: v for k, v in vars(args).items() if k != "out"}
    with tempfile.TemporaryDirectory() as d:
        if "writers" in args.parts:
            print("writers side by side ...", file=sys.stderr, flush=True)
            results["writers"] = writers_side_by_side()
        if "burst" in args.parts:
            print(f"a burst of {args.burst} states ...", file=sys.stderr, flush=True)
            results["burst"] = run_stream(0.0, args.burst / 1000, Path(d) / "burst")
        if "stream" in args.parts:
            results["stream"] = {}
            for rate in args.rates:
                seconds = args.seconds_10k if rate == 10000 else args.seconds
                print(f"streaming {seconds:g} s at {rate:g} Hz ...", file=sys.stderr, flush=True)
                results["stream"][f"{rate:g}"] = run_stream(rate, seconds, Path(d) / f"stream-{int(rate)}")
        if "max" in args.parts:
            rows = []
            for rate in args.max_rates:
                print(f"max: {rate:g} Hz for 10 s ...", file=sys.stderr, flush=True)
                rows.append(run_stream(rate, 10.0, Path(d) / f"max-{int(rate)}"))
                if rows[-1]["lost"] or rows[-1]["achieved_rate_hz"] < 0.95 * rate:
                    break
            ok = [r for r in rows if r["lost"] == 0 and r["achieved_rate_hz"] >= 0.95 * r["rate_hz"]]
            results["max"] = {"runs": rows, "highest_zero_loss_hz": max((r["achieved_rate_hz"] for r in ok), default=None)}
        if "kills" in args.parts:
            print(f"{args.kills} random SIGKILLs at {args.kill_rate:g} Hz ...", file=sys.stderr, flush=True)
            results["kills"] = run_kills(args.kill_rate, args.kills, Path(d) / "kills", args.chunk_seconds, args.seed)
        if "flood" in args.parts:
            print("flood ...", file=sys.stderr, flush=True)
            results["flood"] = run_flood(Path(d) / "flood", keys=10_000 if args.quick else 66_000)
        if "soak" in args.parts:
            print(f"soak {args.soak_minutes:g} min ...", file=sys.stderr, flush=True)
            results["soak"] = run_soak(Path(d) / "soak", args.soak_minutes, args.soak_split_bytes, args.soak_budget_bytes)
    results["machine"]["loadavg_after"] = os.getloadavg()
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(results, indent=2) + "\n")
    report(results)
    print(f"wrote {out}")
    return 0


def report(results: dict) -> None:
    if "writers" in results:
        w = results["writers"]
        ours, plain = w["recorder_writer"], w["plain_writer_raw_frames"]
        print(f"\nper state message, in one process ({w['messages']} real state frames of {w['raw_frame_bytes']} bytes):")
        print("| writer | CPU us / message | bytes / message in the file |\n|---|---:|---:|")
        print(f"| recorder's writer (checks, CDR state + JointState, zstd) | {ours['us_per_message']:.1f} | {ours['bytes_per_message']:.0f} |")
        print(f"| mcap Writer, the raw frames (plain) | {plain['us_per_message']:.1f} | {plain['bytes_per_message']:.0f} |")
        rm = w["plain_writer_recorder_messages"]
        print(f"| mcap Writer, the recorder's messages (per state) | {rm['us_per_message']:.1f} | {rm['bytes_per_message']:.0f} |")
    if "stream" in results or "burst" in results:
        plain = results.get("writers", {}).get("plain_writer_raw_frames", {}).get("us_per_message")
        print("\n| state rate | put | recorded | lost | recorder CPU / message | x plain writer | recorder CPU | bytes / state | queue high |")
        print("|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
        rows = ([results["burst"]] if "burst" in results else []) + list(results.get("stream", {}).values())
        for r in rows:
            x = f"{r['recorder_cpu_us_per_message'] / plain:.1f}x" if plain else "-"
            print(f"| {r['achieved_rate_hz']:.0f} Hz x {r['seconds']:g} s | {r['put']} | {r['recorded']} | {r['lost']} | "
                  f"{r['recorder_cpu_us_per_message']:.1f} us | {x} | {r['recorder_cpu_fraction']:.1%} | "
                  f"{r['bytes_per_state']:.0f} | {r['queue_high']} |")
    if "max" in results:
        print(f"\nhighest state rate with zero loss: {results['max']['highest_zero_loss_hz']}")
    if "kills" in results:
        k = results["kills"]
        print(f"\nSIGKILL x {k['kills']} at {k['rate_hz']:g} Hz (chunk period {k['chunk_seconds']:g} s): worst loss "
              f"{k['worst_lost_messages']} messages = {k['worst_lost_seconds']:.3f} s, mean {k['mean_lost_seconds']:.3f} s; "
              f"every file contiguous from its first state: {k['all_contiguous']}")
    if "flood" in results:
        f = results["flood"]
        print(f"\nflood ({f['keys']} keys in {f['keys_put_s']:.1f} s, then {f['big_frames']} x {f['big_mib']} MiB): alive "
              f"{f['recorder_alive_after']}, RSS {f['rss_before_mb']:.0f} -> peak {f['rss_peak_mb']:.0f} -> "
              f"{f['rss_after_mb']:.0f} MB, states recorded {f['states_recorded']} (contiguous {f['states_contiguous']}), "
              f"dropped {f['dropped_by_reason']}, quarantined {f['quarantined']} ({f['quarantined_with_bytes']} with "
              f"their bytes), exit codes {f['exit_codes']}")
    if "soak" in results:
        s = results["soak"]
        print(f"\nsoak {s['minutes']:g} min at 1 kHz: published {s['published']}, lost in the kept splits "
              f"{s['lost_in_kept_splits']} (recorder dropped {s['recorder_dropped']}), disk max {s['disk_mb_max']:.0f} MB "
              f"(budget {s['budget_bytes'] / 1e6:.0f} MB + sim.rrd budget), splits removed {s['splits_removed']}")
        for n, r in s["rss"].items():
            print(f"  {n}: RSS first minute {r['first_minute_mb']:.0f} MB, last minute {r['last_minute_mb']:.0f} MB")


if __name__ == "__main__":
    sys.exit(main())
