"""Benchmark: the speed rows of issue 16, before and after, on the same machine in one run.

The ``before`` checkout (default ``4dcc26c``, the code when issue 16 was filed) is exported with
``git archive`` into a temporary directory; each checkout then runs *its own* benchmark scripts
with its own ``ferl`` (``PYTHONPATH`` = that checkout), one after the other, and the rows are read
from the JSON files the scripts write (their format is the same in both):

* one feature, 10 real laptop traces, 100 epochs, batch 32 (``bench/feature_learning.py``: ``ours``,
  best of 3);
* 100 cold start/goal pairs with a learned reward, wall, and their mean cost (``bench/planner.py``:
  ``batch``; ``loop``: the naive Python loop of one-problem calls); one problem cold (``one``, median of 3); 30 problems after a small reward
  change, warm-started vs cold (``maxent_warm_start_30``, CPU seconds).

Writes ``results/bench_before_after.json`` (both JSON outputs, the commands, the load average) and
prints a Markdown table for the README. The experiments' wall times are not rerun here (hours);
their before/after figures come from their own ``results.json`` timings.

    python bench/before_after.py [--before REF] [--dataset DIR] [--quick]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_DATASET = ROOT.parent / "shared" / "data" / "ferl-dataset"


def export(ref: str, into: Path) -> Path:
    """The tree of ``ref`` written to ``into`` (no .git): the code as it was."""
    archive = subprocess.run(["git", "-C", str(ROOT), "archive", ref], check=True, capture_output=True).stdout
    into.mkdir(parents=True, exist_ok=True)
    subprocess.run(["tar", "-x", "-C", str(into)], input=archive, check=True)
    return into


def run_bench(checkout: Path, script: str, args: list[str], out: Path) -> tuple[dict[str, Any], float]:
    """``python <checkout>/bench/<script> ... --out out`` with that checkout's ferl; its JSON and wall time."""
    env = {**os.environ, "PYTHONPATH": str(checkout), "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1",
           "MKL_NUM_THREADS": "1"}
    check = subprocess.run([sys.executable, "-c", "import ferl; print(ferl.__file__)"], env=env, cwd=checkout,
                           check=True, capture_output=True, text=True).stdout.strip()
    if not check.startswith(str(checkout)):
        raise RuntimeError(f"{checkout}: imports ferl from {check}, not from the checkout")
    t0 = time.perf_counter()
    subprocess.run([sys.executable, str(checkout / "bench" / script), *args, "--out", str(out)], env=env,
                   cwd=checkout, check=True, stdout=subprocess.DEVNULL)
    return json.loads(out.read_text()), time.perf_counter() - t0


def rows_of(features: dict[str, Any], planner: dict[str, Any]) -> dict[str, float]:
    warm = planner["maxent_warm_start_30"]
    return {
        "feature_s": features["results"]["ours"]["seconds"],
        "planner_100_wall_s": planner["batch"]["wall_s"],
        "planner_100_mean_cost": planner["batch"]["mean_cost"],
        "planner_100_loop_wall_s": planner["loop"]["wall_s"],
        "planner_one_wall_s": planner["one"]["wall_s"],
        "planner_30_warm_cpu_s": warm["warm"]["cpu_s"],
        "planner_30_cold_cpu_s": warm["cold"]["cpu_s"],
    }


def table(before: dict[str, float], after: dict[str, float], ref: str, head: str) -> str:
    lines = [f"| what | before ({ref}) | after ({head}) | ratio |", "|---|---|---|---|"]
    spec = [("one feature, 10 real traces, 100 epochs, batch 32", "feature_s", "s"),
            ("100 start/goal pairs, learned reward (wall)", "planner_100_wall_s", "s"),
            ("  their mean cost", "planner_100_mean_cost", ""),
            ("  the same 100 in a Python loop of one-problem calls (naive)", "planner_100_loop_wall_s", "s"),
            ("one problem, cold", "planner_one_wall_s", "s"),
            ("30 problems after a small reward change, warm (CPU)", "planner_30_warm_cpu_s", "s"),
            ("  the same, cold (CPU)", "planner_30_cold_cpu_s", "s")]
    for label, key, unit in spec:
        b, a = before[key], after[key]
        ratio = f"{b / a:.2f}x" if unit else f"{(a - b) / abs(b) * 100:+.2f} %"
        lines.append(f"| {label} | {b:.3f}{' ' + unit if unit else ''} | {a:.3f}{' ' + unit if unit else ''} | {ratio} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--before", default="4dcc26c", help="git ref of the 'before' code (default: 4dcc26c)")
    ap.add_argument("--dataset", type=Path, default=DEFAULT_DATASET)
    ap.add_argument("--quick", action="store_true", help="the scripts' smoke settings (not for the README)")
    ap.add_argument("--out", type=Path, default=ROOT / "results" / "bench_before_after.json")
    args = ap.parse_args(argv)
    head = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], check=True, capture_output=True,
                          text=True).stdout.strip()
    quick = ["--quick"] if args.quick else []
    runs: dict[str, Any] = {}
    with tempfile.TemporaryDirectory(prefix="ferl-before-") as tmp:
        checkouts = {"before": export(args.before, Path(tmp) / "before"), "after": ROOT}
        for name, checkout in checkouts.items():
            load = os.getloadavg()[0]
            print(f"{name}: {checkout} (load {load:.2f})", file=sys.stderr)
            script = (checkout / "bench" / "feature_learning.py").read_text()
            no_lockstep = ["--lockstep-models", "0"] if "--lockstep-models" in script else []
            features, tf = run_bench(checkout, "feature_learning.py",
                                     ["--dataset", str(args.dataset), "--naive-epochs", "2", *no_lockstep, *quick],
                                     Path(tmp) / f"{name}_features.json")
            planner, tp = run_bench(checkout, "planner.py", ["--dataset", str(args.dataset), *quick],
                                    Path(tmp) / f"{name}_planner.json")
            runs[name] = {"rows": rows_of(features, planner), "feature_learning": features, "planner": planner,
                          "load_average_1m_before": round(load, 2), "script_seconds": [round(tf, 1), round(tp, 1)]}
            print(f"{name}: {json.dumps(runs[name]['rows'])}", file=sys.stderr)
    md = table(runs["before"]["rows"], runs["after"]["rows"], args.before, head)
    result = {"benchmark": "before_after", "before": args.before, "after": head, "quick": args.quick,
              "cpus": os.cpu_count(), "runs": runs, "table": md}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=1) + "\n")
    print(md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
