"""``ferl feature learn`` / ``ferl feature predict``: learn a feature from traces, evaluate a model.

* ``ferl feature learn --traces PATH --feature NAME [--n-traces N] [--seed S] [--space SPACE]
  [--epochs E] --out MODEL``: PATH is a trace file or directory in the project's format, or an
  original dataset pickle ``*.p`` (read with the restricted importer and reversed to high -> low).
* ``ferl feature predict MODEL --states FILE.npz --out FILE.npy``: ``states`` (n, 97) in the
  published layout -> normalised feature values (n,) float64.
* ``ferl feature states (--from PATH | --test-states N) --out FILE.npz``: the ``states.npz`` that
  ``predict`` takes, from trace or trajectory files (a file, a folder, or a session folder: its
  ``traces/``), or the paper's N random test states.
"""

from __future__ import annotations

import argparse
import io
import json
import sys
import time
import zipfile
from pathlib import Path

import numpy as np

from ferl.features.traces import FeatureTrace
from ferl.features.spaces import DEFAULT_SPACE, SELECTORS, space_names
from ferl.state import check_states
from ferl.cli.main import COMMANDS


SPACES = space_names() + SELECTORS  # = ferl.features.training.SPACES, without importing torch here


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("feature", help=COMMANDS["feature"][1])
    fsub = p.add_subparsers(dest="feature_command", metavar="ACTION", required=True)
    learn = fsub.add_parser("learn", help="learn one feature from feature traces (Alg. 1)")
    learn.add_argument("--traces", required=True, help="trace file or directory (ferl format) or an original traces_*.p")
    learn.add_argument("--feature", required=True, help="name of the feature the traces teach")
    learn.add_argument("--n-traces", type=int, default=None, help="use only the first N traces (default: all)")
    learn.add_argument("--seed", type=int, default=0)
    learn.add_argument("--space", choices=SPACES, default=DEFAULT_SPACE,
                       help=f"input space (default {DEFAULT_SPACE}): cv = cross-validated on held-out traces over "
                            "rel-objects, ee-rel, 27d, 9d; a subspace of the paper (36d, 27d, ...); an object-relative "
                            "space (rel-objects, ...); or auto = heuristic of App. B.3")
    learn.add_argument("--epochs", type=int, default=None, help="epochs (default 100, App. C.1)")
    learn.add_argument("--out", required=True, help="output model file (.safetensors)")
    learn.add_argument("--quiet", action="store_true", help="no per-epoch progress on stderr")
    learn.set_defaults(func=_learn)
    pred = fsub.add_parser("predict", help="evaluate a learned feature on states")
    pred.add_argument("model", help="learned feature file")
    pred.add_argument("--states", required=True, help=".npz with an array 'states' (n, 97)")
    pred.add_argument("--out", required=True, help="output .npy of normalised values (n,)")
    pred.set_defaults(func=_predict)
    st = fsub.add_parser("states", help="write the states.npz that `predict` takes (from traces, a session, or test states)")
    src = st.add_mutually_exclusive_group(required=True)
    src.add_argument("--from", dest="source", metavar="PATH",
                     help="trace or trajectory file(s): a file, a folder, or a session folder (recordings/<session>)")
    src.add_argument("--test-states", type=int, metavar="N", help="N random test states of the paper's sampler")
    st.add_argument("--seed", type=int, default=0, help="seed of --test-states")
    st.add_argument("--out", required=True, help="output .npz with an array 'states' (n, 97)")
    st.set_defaults(func=_states)


def read_traces(path: str | Path, feature: str) -> list[FeatureTrace]:
    """Traces from a ferl trace file / directory, or from an original dataset pickle (``*.p``)."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"--traces: {path}: no such file or directory")
    if path.is_file() and path.suffix == ".p":
        from ferl.io.dataset import read_dataset_traces

        return read_dataset_traces(path, feature)
    from ferl.io.format import load_traces

    traces = load_traces(path, feature)
    if not traces:
        raise ValueError(f"--traces: {path}: no traces of feature {feature!r}")
    return traces


def _learn(args: argparse.Namespace) -> int:
    import dataclasses

    import torch

    from ferl.features.training import TrainConfig, learn_feature

    torch.set_num_threads(1)
    traces = read_traces(args.traces, args.feature)
    if args.n_traces is not None:
        if args.n_traces < 1 or args.n_traces > len(traces):
            raise ValueError(f"--n-traces: expected 1..{len(traces)}, got {args.n_traces}")
        traces = traces[: args.n_traces]
    config = TrainConfig(space=args.space)
    if args.epochs is not None:
        config = dataclasses.replace(config, epochs=args.epochs)
    t0 = time.perf_counter()

    def progress(d: dict) -> None:
        if args.quiet:
            return
        if d["epoch"] == d["epochs"] or (d["phase"] != "cv" and (d["epoch"] % 10 == 0 or d["phase"] != "train")):
            print(f"[{d['phase']} {d['space']}] epoch {d['epoch']}/{d['epochs']} loss {d['loss']:.4f}",
                  file=sys.stderr, flush=True)

    model = learn_feature(traces, args.feature, config, seed=args.seed, progress=progress)
    out = model.save(args.out)
    summary = {"model": str(out), "feature": model.feature, "space": model.space, "traces": len(traces),
               "tuples": model.provenance["n_ordered"] + model.provenance["n_equivalence"],
               "seconds": round(time.perf_counter() - t0, 3)}
    if model.heuristic:
        summary["heuristic_losses"] = model.heuristic["losses"]
    if model.selection:
        summary["cv_scores"] = {k: round(v, 4) for k, v in model.selection["scores"].items()}
    print(json.dumps(summary))
    return 0


def _predict(args: argparse.Namespace) -> int:
    from ferl.features.learned import LearnedFeature

    model = LearnedFeature.load(args.model)
    path = Path(args.states)
    try:
        with np.load(path, allow_pickle=False) as z:
            if "states" not in z.files:
                raise KeyError(f"--states: {path}: no array 'states' (found {z.files})")
            states = z["states"]
    except FileNotFoundError:
        raise FileNotFoundError(f"--states: {path}: no such file") from None
    except (zipfile.BadZipFile, EOFError, OSError, ValueError) as exc:  # ValueError: not a zip, taken as pickle
        raise ValueError(f"--states: {path}: not a readable .npz ({exc})") from None
    states = check_states(states, f"--states {path}: states")
    values = model.predict(states)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    np.save(out, values)
    print(json.dumps({"out": str(out), "n": int(len(values)), "min": float(values.min()) if len(values) else None,
                      "max": float(values.max()) if len(values) else None}))
    return 0


def collect_states(source: str | Path) -> np.ndarray:
    """(n, 97) states of every trace or trajectory file under ``source`` (a session folder: its traces/)."""
    from ferl.io.format import BadFile, load_traces, load_trajectories

    path = Path(source)
    if not path.exists():
        raise FileNotFoundError(f"--from: {path}: no such file or directory")
    if path.is_dir() and (path / "traces").is_dir():
        path = path / "traces"
    try:
        parts = [t.states for t in load_traces(path)]
    except BadFile:
        parts = []
    if not parts:
        try:
            parts = [t.states for t in load_trajectories(path)]
        except BadFile as exc:
            raise ValueError(f"--from: {path}: no trace or trajectory files ({exc})") from None
    if not parts:
        raise ValueError(f"--from: {path}: no trace or trajectory files")
    return np.concatenate([np.asarray(s, dtype=np.float64) for s in parts])


def _states(args: argparse.Namespace) -> int:
    from ferl.fileio import write_atomic

    if args.test_states is not None:
        if args.test_states < 1:
            raise ValueError(f"--test-states: expected a positive integer, got {args.test_states}")
        from ferl.world.sampling import test_states

        states = test_states(args.test_states, seed=args.seed)
    else:
        states = collect_states(args.source)
    states = check_states(states, "states")
    buf = io.BytesIO()
    np.savez(buf, states=states)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(out, buf.getvalue(), mode=0o644)
    print(json.dumps({"out": str(out), "n": int(len(states))}))
    return 0
