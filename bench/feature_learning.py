"""Benchmark: the project's feature trainer vs naive trainers, same seeds, same batches.

Task: the laptop feature from the first 10 real laptop traces (36-D, 2 x 64, 100 epochs, batch
32; ~5,300 tuples, ~16,600 Adam steps). Trainers, all from the same initial network and the
same shuffles (so they take the same steps up to float rounding):

* ``ours``: ``ferl.features.training.learn_feature`` (the compiled step, ``trainer="compiled"``: one evaluation
  per unique state per step, a whole epoch per call of the numba kernel; :mod:`ferl.features.compiled`).
* ``numpy``: the same trainer with the float32 NumPy kernel it replaced (``trainer="fast"``: ~40 NumPy calls per step).
* ``torch``: the same trainer with autograd + ``torch.optim.Adam`` (``TrainConfig(trainer="torch")``).
* ``reference``: the reference's pipeline without its DataLoader: per step the network is run on
  the 32 first and the 32 second states of the batch's tuples (each state evaluated once per
  tuple it is in), loss of Eq. 6, autograd, ``torch.optim.Adam``.
* ``naive``: a per-tuple trainer: per step a Python loop over the 32 tuples, each tuple's loss
  from ``naive_tuple_loss`` (two forward passes per tuple), summed, autograd, ``torch.optim.Adam``.

* ``lockstep``: K networks (seeds 0..K-1, half on 36d and half on 9d: two input widths) trained by
  ``ferl.features.lockstep.learn_features_lockstep`` in one run, against the same K trained one at a
  time with ``learn_feature``: models per second of each, and the largest difference of their
  normalised predictions on the test states (training is chaotic over many epochs: float rounding
  alone moves predictions by a few 0.01 after 5+ epochs, as ``torch`` vs ``ours`` shows).
  ``--device cuda`` (where a GPU is lent) adds the same lockstep run on the GPU (``--devices cpu,cuda``).

Quality: MSE_norm (``ferl.features.evaluation.mse_norm``) on the paper's 10,000 test states.
Writes ``results/bench_feature_learning.json`` (with its config) and prints a table.

    python bench/feature_learning.py [--dataset DIR] [--epochs 100] [--naive-epochs 100] [--quick]
        [--lockstep-models 32] [--lockstep-epochs 20] [--devices cpu[,cuda]] [--only-lockstep]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402
import torch  # noqa: E402
import torch.nn.functional as F  # noqa: E402

from ferl.features.evaluation import mse_norm, random_predictions  # noqa: E402
from ferl.features.ground_truth import ground_truth  # noqa: E402
from ferl.features.learned import LearnedFeature  # noqa: E402
from ferl.features.loss import naive_tuple_loss  # noqa: E402
from ferl.features.network import make_net  # noqa: E402
from ferl.features.pairs import TupleDataset  # noqa: E402
from ferl.features.engine import flush_denormals  # noqa: E402
from ferl.features.lockstep import FeatureJob, learn_features_lockstep  # noqa: E402
from ferl.features.training import TrainConfig, learn_feature  # noqa: E402
from ferl.seeding import Learning, derive_seed  # noqa: E402
from ferl.io.dataset import read_dataset_traces  # noqa: E402
from ferl.state import SUBSPACES  # noqa: E402
from ferl.world.sampling import test_states  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def _batches(data: TupleDataset, rng: np.random.Generator, batch_size: int):
    perm = rng.permutation(data.n_tuples)
    for i in range(0, len(perm), batch_size):
        yield perm[i : i + batch_size]


def train_reference(data: TupleDataset, cfg: TrainConfig, seed: int, epochs: int, per_tuple: bool) -> tuple[LearnedFeature, int]:
    """The reference's steps (network evaluated per tuple element); returns the model and its step count."""
    sub = SUBSPACES[cfg.space]
    X = torch.from_numpy(sub(data.states)).float()
    net = make_net(sub.dim, cfg.hidden, derive_seed(seed, Learning.INIT))
    net.train()
    opt = torch.optim.Adam(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    rng = np.random.default_rng(derive_seed(seed, Learning.SHUFFLE))
    tuples, is_eq, offs = data.tuples, data.is_equivalence, data.offsets
    steps = 0
    for _ in range(epochs):
        with torch.no_grad():
            v = net(X)
        value_range = float(v.max() - v.min())  # the paper's per-epoch normaliser (feature range)
        for idx in _batches(data, rng, cfg.batch_size):
            t, e, o = tuples[idx], is_eq[idx], offs[idx]
            if per_tuple:
                loss = sum(
                    naive_tuple_loss(net, X[a], X[b], bool(q), cfg.lam, float(ca), float(cb), value_range)
                    for (a, b), q, (ca, cb) in zip(t, e, o)
                ) / len(idx)
            else:
                d = net(X[t[:, 0]]) - net(X[t[:, 1]]) + torch.from_numpy((o[:, 0] - o[:, 1]) * value_range).float()
                eq = torch.from_numpy(e)
                loss = torch.where(eq, cfg.lam * (F.softplus(-d) + F.softplus(d)), F.softplus(-d)).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
            steps += 1
    with torch.no_grad():
        v = net(X)
    net.eval()
    model = LearnedFeature(net=net, space=cfg.space, indices=sub.indices, normaliser=(float(v.min()), float(v.max())),
                           feature="laptop", seed=seed)
    return model, steps


def bench_lockstep(traces, S, models: int, epochs: int, devices: list[str], seed: int) -> dict:
    """Models per second: K networks one at a time vs in lockstep (per device), same jobs, same run."""
    jobs = [FeatureJob(traces, "laptop", TrainConfig(epochs=epochs), seed=seed + k, space=("36d", "9d")[k % 2])
            for k in range(models)]
    t0 = time.perf_counter()
    one = [learn_feature(list(j.traces), j.feature, j.config, j.seed, j.space) for j in jobs]
    t_one = time.perf_counter() - t0
    print(f"lockstep bench: {models} models one at a time: {t_one:.2f} s", file=sys.stderr)
    ref = np.array([m.predict(S) for m in one])
    rows = {"one_at_a_time": {"seconds": t_one, "models_per_s": models / t_one}}
    for dev in devices:
        if dev.startswith("cuda") and not torch.cuda.is_available():
            rows[f"lockstep_{dev}"] = {"skipped": "no CUDA device"}
            continue
        if dev.startswith("cuda"):  # warm up the CUDA context and kernels outside the timing
            learn_features_lockstep(jobs[:2], device=dev)
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        lock = learn_features_lockstep(jobs, device=dev)
        sec = time.perf_counter() - t0
        diff = float(np.abs(np.array([m.predict(S) for m in lock]) - ref).max())
        rows[f"lockstep_{dev}"] = {"seconds": sec, "models_per_s": models / sec, "speedup_vs_one_at_a_time": t_one / sec,
                                   "max_abs_prediction_difference": diff}
        print(f"lockstep {dev}: {sec:.2f} s ({t_one / sec:.1f}x), max |diff| {diff:.2e}", file=sys.stderr)
    return {"models": models, "epochs": epochs, "spaces": ["36d", "9d"], "rows": rows}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dataset", default=str(ROOT.parent / "shared" / "data" / "ferl-dataset"))
    ap.add_argument("--epochs", type=int, default=100)
    ap.add_argument("--naive-epochs", type=int, default=None,
                    help="epochs for the per-tuple trainer (default: --epochs); fewer -> its time is also extrapolated")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--n-test", type=int, default=10000)
    ap.add_argument("--repeats", type=int, default=3, help="timed runs of our trainer (the best is reported)")
    ap.add_argument("--quick", action="store_true", help="tiny settings for a smoke run")
    ap.add_argument("--lockstep-models", type=int, default=32, help="networks of the lockstep comparison (0: skip it)")
    ap.add_argument("--lockstep-epochs", type=int, default=20)
    ap.add_argument("--devices", default="cpu", help="comma list of devices for the lockstep run: cpu, cuda")
    ap.add_argument("--only-lockstep", action="store_true", help="run only the lockstep comparison")
    ap.add_argument("--out", default=str(ROOT / "results" / "bench_feature_learning.json"))
    args = ap.parse_args(argv)
    if args.quick:
        args.epochs, args.naive_epochs, args.n_test, args.repeats = 2, 1, 500, 1
        args.lockstep_models, args.lockstep_epochs = min(args.lockstep_models, 4), 2
    naive_epochs = args.epochs if args.naive_epochs is None else args.naive_epochs
    torch.set_num_threads(1)

    traces = read_dataset_traces(Path(args.dataset) / "traces_laptop.p")[:10]
    cfg = TrainConfig(epochs=args.epochs, space="36d")
    data = TupleDataset.from_traces(traces, cfg.equiv_repeat)
    S = test_states(args.n_test, seed=0)
    truth = ground_truth("laptop", S)
    rand = random_predictions(cfg.space, S, cfg.hidden, n=10)
    print(f"laptop, {len(traces)} traces, {len(data.states)} unique states, {data.n_tuples} tuples/epoch, "
          f"36d, {cfg.hidden}, {args.epochs} epochs", file=sys.stderr)

    learn_feature(traces[:2], "laptop", dataclasses.replace(cfg, epochs=1))  # load the compiled kernel (numba) first
    lockstep = (bench_lockstep(traces, S, args.lockstep_models, args.lockstep_epochs, args.devices.split(","), args.seed)
                if args.lockstep_models else None)
    rows = {} if args.only_lockstep else trainer_rows(args, traces, cfg, data, S, truth, rand, naive_epochs)
    result = {
        "config": {"script": "bench/feature_learning.py", "seed": args.seed, "feature": "laptop", "n_traces": len(traces),
                   "space": cfg.space, "train_config": dataclasses.asdict(cfg), "n_test": args.n_test, "test_seed": 0,
                   "n_random_nets": 10, "tuples_per_epoch": data.n_tuples, "unique_states": int(len(data.states)),
                   "torch_threads": torch.get_num_threads(), "machine": platform.processor() or platform.machine(),
                   "cpu_count": os.cpu_count(), "load_average": os.getloadavg()},
        "results": rows,
        "lockstep": lockstep,
    }
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(result, indent=2))
    print(f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} cores")
    if rows:
        print(f"{'trainer':10s} {'epochs':>6s} {'steps':>7s} {'seconds':>9s} {'cpu s':>8s} {'x ours':>7s} {'MSE_norm':>9s}")
    for name, row in rows.items():
        sec = row.get("seconds_extrapolated", row["seconds"])
        mark = "*" if "seconds_extrapolated" in row else " "
        csec = row.get("cpu_seconds_extrapolated", row["cpu_seconds"])
        print(f"{name:10s} {row['epochs']:6d} {row['steps']:7d} {sec:8.2f}{mark} {csec:8.2f} "
              f"{row['ratio_vs_ours']:7.1f} {row['mse_norm']:9.4f}")
    if any("seconds_extrapolated" in r for r in rows.values()):
        print("* extrapolated to the full number of epochs from a shorter run")
    if lockstep:
        print(f"lockstep: {lockstep['models']} models (36d / 9d), {lockstep['epochs']} epochs each")
        for name, row in lockstep["rows"].items():
            if "skipped" in row:
                print(f"  {name:16s} skipped: {row['skipped']}")
                continue
            extra = (f" {row['speedup_vs_one_at_a_time']:5.1f}x  max |pred diff| {row['max_abs_prediction_difference']:.1e}"
                     if "speedup_vs_one_at_a_time" in row else "")
            print(f"  {name:16s} {row['seconds']:8.2f} s {row['models_per_s']:7.2f} models/s{extra}")
    print(f"wrote {out}")
    return 0


def trainer_rows(args, traces, cfg, data, S, truth, rand, naive_epochs) -> dict:
    """One network, our trainer vs the naive ones (the original benchmark)."""
    rows = {}
    times = []
    cpu = []
    for r in range(args.repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        ours = learn_feature(traces, "laptop", cfg, seed=args.seed)
        times.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
        print(f"ours run {r + 1}: {times[-1]:.3f} s (cpu {cpu[-1]:.3f} s)", file=sys.stderr)
    steps = -(-data.n_tuples // cfg.batch_size) * args.epochs
    rows["ours"] = {"seconds": min(times), "cpu_seconds": min(cpu), "all_seconds": times, "epochs": args.epochs,
                    "steps": steps, "mse_norm": mse_norm(ours.predict(S), truth, rand)}

    times, cpu = [], []
    for r in range(args.repeats):  # the NumPy kernel the compiled step replaced (same steps to float rounding)
        t0, c0 = time.perf_counter(), time.process_time()
        m = learn_feature(traces, "laptop", dataclasses.replace(cfg, trainer="fast"), seed=args.seed)
        times.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    rows["numpy"] = {"seconds": min(times), "cpu_seconds": min(cpu), "all_seconds": times, "epochs": args.epochs,
                     "steps": steps, "mse_norm": mse_norm(m.predict(S), truth, rand)}
    print(f"numpy kernel: {rows['numpy']['seconds']:.2f} s", file=sys.stderr)

    t0, c0 = time.perf_counter(), time.process_time()
    m = learn_feature(traces, "laptop", dataclasses.replace(cfg, trainer="torch"), seed=args.seed)
    rows["torch"] = {"seconds": time.perf_counter() - t0, "cpu_seconds": time.process_time() - c0, "epochs": args.epochs,
                     "steps": steps, "mse_norm": mse_norm(m.predict(S), truth, rand)}
    print(f"torch: {rows['torch']['seconds']:.2f} s", file=sys.stderr)

    for name, per_tuple, ep in (("reference", False, args.epochs), ("naive", True, naive_epochs)):
        t0, c0 = time.perf_counter(), time.process_time()
        with flush_denormals():
            m, n_steps = train_reference(data, cfg, args.seed, ep, per_tuple)
        sec, csec = time.perf_counter() - t0, time.process_time() - c0
        row = {"seconds": sec, "cpu_seconds": csec, "epochs": ep, "steps": n_steps,
               "mse_norm": mse_norm(m.predict(S), truth, rand)}
        if ep != args.epochs:
            row["seconds_extrapolated"] = sec * args.epochs / ep
            row["cpu_seconds_extrapolated"] = csec * args.epochs / ep
            row["note"] = f"ran {ep} of {args.epochs} epochs; time extrapolated linearly, mse_norm after {ep} epochs"
        rows[name] = row
        print(f"{name}: {sec:.2f} s for {ep} epochs", file=sys.stderr)

    ours_s = rows["ours"]["seconds"]
    ours_c = rows["ours"]["cpu_seconds"]
    for name, row in rows.items():
        row["ratio_vs_ours"] = row.get("seconds_extrapolated", row["seconds"]) / ours_s
        row["cpu_ratio_vs_ours"] = row.get("cpu_seconds_extrapolated", row["cpu_seconds"]) / ours_c
    return rows


if __name__ == "__main__":
    sys.exit(main())
