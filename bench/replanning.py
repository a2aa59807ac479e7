"""Benchmark: interactive replanning in the live online scenario, from the end of a push to the new
trajectory executing, read from the recorded session (issue 16.3: p95 under 0.3 s on 2 cores).

It runs the live online scenario's pieces as ``ferl up --scenario online`` starts them (recorder,
sim and reward-learner as separate processes, with the scenario's reward-learner settings: 20 s
task, 50 planner iterations, 60 solver iterations; capture and the feature learner are not needed
because no feature is taught), and this process plays the person: during each plan it lifts the
hand where the plan hugs the table (``--force`` N up for ``--push-s`` s), or, once the robot no
longer weighs the table, presses it down. The table feature explains such pushes, so the robot
updates its weights and replans the rest of the task at once (no query).
It pushes ``--pushes`` times, then stops the services and reads ``recordings/<session>/session.mcap``
(:func:`services.session.reader.open_recording`):

* push end: the sim's ``interaction`` message of phase ``end``, its ``end_time`` (sim clock: the
  instant every joint torque fell below its threshold; the detector confirms 50 ms later);
* trajectory start: the next reward-learner ``reward-state`` with phase ``executing`` and a new
  ``plan_id``, its ``start_time`` (sim clock: the sim state in which the new trajectory began);
  when that plan is ``provisional`` (the plan made during the push, executed at once), the plan
  under the updated weights that follows is also reported: when it was sent (``final_sent_s``) and
  when it takes over (``final_takes_over_s``, its ``info.takes_over_at``: the arm reaches its first
  waypoint, ahead on the provisional plan);

latency = start - end per push (both the sim's clock, which runs at wall speed), with p50 / p95 /
max, the load average, and the reward learner's own split (confidence, update, planning seconds,
from ``reward-learner/online.json``). Writes ``results/bench_replanning.json``.

    python bench/replanning.py [--pushes 8] [--recordings DIR] [--keep]

The services run from the working directory (``python -m services.X``): to measure another checkout,
run this file from there with its interpreter (``cd /work/main && .venv/bin/python /path/to/bench/replanning.py``)
(the same script, that checkout's services and ferl).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import time
import uuid
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
os.environ.setdefault("OMP_NUM_THREADS", "1")
try:  # the interpreter's own checkout (its editable install), else this file's
    import services  # noqa: F401
except ImportError:
    sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402


def log(msg: str) -> None:
    print(f"[bench_replanning] {msg}", file=sys.stderr, flush=True)


def run_session(recordings: Path, pushes: int, force: float, push_s: float, duration: float, table_weight: float,
                confidence: str, extra: list[str] = ()) -> str:
    """Start recorder + sim + reward-learner, push ``pushes`` times, stop; returns the session name."""
    from ferl.sim import Push
    from services.common.bus import Bus, BusConfig, loopback_endpoint
    from services.common.messages import encode_command
    from services.common.supervisor import Collector, ServiceGroup, wait_up, wait_until
    from services.reward_learner.keys import OnlineKeys

    endpoint = loopback_endpoint()
    session = f"bench-replan-{uuid.uuid4().hex[:6]}"
    bus = Bus(BusConfig(listen=(endpoint,)), session, "teacher")
    bus.announce()
    ok = OnlineKeys(bus.keys)
    reward, states = Collector(), Collector()
    bus.subscribe(ok.state, "reward-state", reward)
    bus.subscribe(bus.keys.sim_state, "state", states)
    common = ["--session", session, "--connect", endpoint, "--recordings", str(recordings), "--rerun", "off"]
    group = ServiceGroup()
    logs = recordings / session / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    try:
        procs = {
            "recorder": group.start("recorder", *common, "--scenario", "online", stderr_path=logs / "recorder.stderr"),
            "sim": group.start("sim", *common, "--viewer", "off", "--wait-for", "recorder", stderr_path=logs / "sim.stderr"),
            "reward-learner": group.start("reward-learner", *common, "--wait-for", "sim", "--duration", str(duration),
                                          "--weights", f"0,{table_weight}", *(["--confidence", confidence] if confidence else []), *extra, "--solver-iters", "60", "--planner-iterations", "50", "--field-points", "500",
                                          stderr_path=logs / "reward-learner.stderr"),
        }
        wait_up(bus, procs, 90.0)
        log(f"services up; session {session}")

        def latest(cond, timeout, what):
            seen = len(reward.messages)
            ok_ = wait_until(lambda: any(cond(m.fields) for m in reward.messages[seen:]), timeout)
            if not ok_:
                raise RuntimeError(f"timed out waiting for {what}: {reward.messages[-1].fields if reward.messages else None}")
            return next(m for m in reward.messages[seen:] if cond(m.fields))

        bus.put(ok.cmd, "reward-command", {"action": "start", "id": 1})
        m = latest(lambda f: f["phase"] == "executing", 120, "the first plan")
        n = 0
        for k in range(pushes):
            # after a push the robot first executes the plan made during it (provisional), then the plan
            # under the updated weights takes over: aim at the one that will be executed
            wait_until(lambda: not reward.messages[-1].fields.get("info", {}).get("provisional"), 5.0)
            last = next((x for x in reversed(reward.messages) if x.fields["phase"] == "executing"), m)
            m = last if last.fields["plan_id"] >= m.fields["plan_id"] else m
            plan_id = int(m.fields["plan_id"])
            # push where the plan hugs the table: wait for the hand to come within 3 cm of the plan's
            # lowest point still ahead (as tests/services/test_reward_learner.py lifts it there)
            from ferl.state import make_states

            plan_q = np.asarray(m.arrays["plan"])
            z = make_states(plan_q, np.asarray(states.messages[-1].arrays["objects"]))[:, 90]
            low = float(z[len(z) // 4:-2].min()) + 0.03
            time.sleep(0.3)
            if not wait_until(lambda: float(states.messages[-1].arrays["pos"][-1][2]) < low, 3 * duration):
                break
            if m.fields["phase"] != "executing" and reward.messages[-1].fields["phase"] != "executing":
                break
            n += 1
            # lift the hand while the robot weighs the table (the table feature explains it: the weight
            # drops), press it down once it does not (explained too: the weight rises again)
            up = float(reward.messages[-1].fields["weights"][1]) > 0.0
            bus.put_encoded(bus.keys.sim_cmd, "command",
                            encode_command(Push(force=np.array([0.0, 0.0, force if up else -force]), duration=push_s),
                                           10_000 + n))
            m = latest(lambda f: f["phase"] in ("querying", "failed", "done")
                       or (f["phase"] == "executing" and f["plan_id"] > plan_id), 60, f"the answer to push {n}")
            plan_id = int(m.fields["plan_id"])
            log(f"push {n}: {m.fields['phase']} plan {m.fields['plan_id']}, weights {m.fields['weights']}")
            if m.fields["phase"] != "executing":
                break
        time.sleep(1.0)
    finally:
        codes = group.interrupt(30)
        group.close()
        bus.close()
    log(f"exit codes {codes}")
    return session


def latencies(session_dir: Path) -> dict:
    """Per push: end (sim s), the next trajectory's start (sim s), their difference; from the MCAP."""
    from services.session.reader import open_session

    rec = open_session(session_dir, allow_cut=True)
    ends, plans = [], []
    for e in rec.entries(["/sim/interaction", "/reward/state"]):
        if e.schema == "interaction":
            f = e.message().fields
            if f["phase"] == "end" and f.get("end_time") is not None:
                ends.append((float(f["end_time"]), int(f["id"]), e.log_time))
        elif e.schema == "reward-state":
            f = e.message().fields
            if f["phase"] == "executing" and f.get("start_time") is not None:
                info = f.get("info") or {}
                over = info.get("takes_over_at")
                plans.append((int(f["plan_id"]), float(f["start_time"]), e.log_time, bool(info.get("provisional")),
                              float(over) if over is not None else float(f["start_time"])))
    first_of: dict[int, tuple] = {}
    for pid, start, lt, provisional, over in plans:
        first_of.setdefault(pid, (start, lt, provisional, over))
    starts = sorted(first_of.values())
    rows = []
    for end, iid, lt_end in sorted(ends):
        nxt = next((p for p in starts if p[0] > end), None)
        if nxt is None:
            continue
        row = {"interaction": iid, "push_end_sim_s": end, "trajectory_start_sim_s": nxt[0],
               "latency_s": nxt[0] - end, "log_latency_s": (nxt[1] - lt_end) / 1e9, "provisional": nxt[2]}
        if nxt[2]:  # the plan under the updated weights: sent when it was planned, taking over later
            final = next((p for p in starts if p[0] > nxt[0] and not p[2]), None)
            if final is not None:
                row.update({"final_sent_s": final[0] - end, "final_takes_over_s": final[3] - end})
        rows.append(row)
    return {"pushes": rows}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--pushes", type=int, default=8)
    ap.add_argument("--force", type=float, default=15.0, help="push force (N, upwards)")
    ap.add_argument("--push-s", type=float, default=0.5)
    ap.add_argument("--duration", type=float, default=20.0, help="sim seconds of the whole task")
    ap.add_argument("--table-weight", type=float, default=60.0,
                    help="the robot's initial table weight (the scenario's: 10, which one lift takes to 0; "
                         "higher keeps every push explained)")
    ap.add_argument("--confidence", default="per_feature",
                    help="the reward learner's --confidence: per_feature (default here) explains every lift by the "
                         "table; with joint some later lifts (beta_table about 0.2) are queried, ending the run; "
                         "'' passes none, for a checkout without the option, whose confidence is per feature)")
    ap.add_argument("--replan-iterations", type=int, help="the reward learner's --replan-iterations (default: its own)")
    ap.add_argument("--learner-option", action="append", default=[], metavar="OPT",
                    help="an extra reward-learner option (repeatable), e.g. --learner-option=--no-provisional")
    ap.add_argument("--recordings", type=Path, help="where the session goes (default: a temporary folder)")
    ap.add_argument("--keep", action="store_true", help="keep the temporary session folder")
    ap.add_argument("--label", default="", help="a name for this run in the output (e.g. before / after)")
    ap.add_argument("--out", type=Path, default=ROOT / "results" / "bench_replanning.json")
    args = ap.parse_args(argv)
    import services

    tmp = None
    recordings = args.recordings
    if recordings is None:
        tmp = recordings = Path(tempfile.mkdtemp(prefix="bench-replanning-"))
    load_before = os.getloadavg()
    t0 = time.perf_counter()
    extra = (["--replan-iterations", str(args.replan_iterations)] if args.replan_iterations else []) + args.learner_option
    session = run_session(recordings, args.pushes, args.force, args.push_s, args.duration, args.table_weight,
                          args.confidence, extra)
    wall = time.perf_counter() - t0
    result = latencies(recordings / session)
    lat = np.array([r["latency_s"] for r in result["pushes"]])
    online = recordings / session / "reward-learner" / "online.json"
    split = {}
    if online.exists():
        recs = json.loads(online.read_text())["records"]
        for key, event, field in (("confidence_s", "interaction", "confidence_seconds"), ("update_s", "update", "seconds"),
                                  ("plan_s", "plan", "plan_seconds"), ("push_plan_s", "push-plan", "seconds")):
            v = [r[field] for r in recs if r["event"] == event and r.get(field) is not None]
            split[key] = [round(x, 4) for x in (v[1:] if key == "plan_s" else v)]  # plan 1 is the task's
        split["provisional"] = [bool(r.get("provisional")) for r in recs if r["event"] == "plan"][1:]
    summary = {"n": int(len(lat))}
    if len(lat):
        summary.update({"p50_s": round(float(np.percentile(lat, 50)), 4), "p95_s": round(float(np.percentile(lat, 95)), 4),
                        "max_s": round(float(lat.max()), 4), "mean_s": round(float(lat.mean()), 4)})
    for key in ("final_sent_s", "final_takes_over_s"):  # after a provisional plan: the final one
        v = np.array([r[key] for r in result["pushes"] if key in r])
        if len(v):
            summary[key] = {"n": int(len(v)), "p50": round(float(np.percentile(v, 50)), 4),
                            "p95": round(float(np.percentile(v, 95)), 4), "max": round(float(v.max()), 4)}
    out = {"benchmark": "replanning", "label": args.label, "services": str(Path(services.__file__).parent),
           "config": {"pushes": args.pushes, "table_weight": args.table_weight, "confidence": args.confidence,
                      "replan_iterations": args.replan_iterations,
                      "learner_options": args.learner_option, "force_n": args.force, "push_s": args.push_s, "duration_s": args.duration,
                      "reward_learner": {"planner_iterations": 50, "solver_iters": 60}},
           "machine": {"cpus": os.cpu_count(), "load_average_before": [round(x, 2) for x in load_before],
                       "load_average_after": [round(x, 2) for x in os.getloadavg()]},
           "session": session, "wall_s": round(wall, 1), "summary": summary, "learner_split_s": split, **result}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out, indent=1) + "\n")
    print(json.dumps({k: out[k] for k in ("label", "services", "summary", "learner_split_s", "machine")}, indent=1))
    if tmp is not None and not args.keep:
        shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
