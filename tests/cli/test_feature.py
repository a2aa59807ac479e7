"""``ferl feature learn`` (as a real process) / ``ferl feature predict``, and their errors."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from ferl.cli.main import main
from ferl.features.ground_truth import ground_truth
from ferl.features.learned import LearnedFeature
from ferl.features.traces import FeatureTrace
from ferl.io.format import save_trace
from ferl.state import make_states
from ferl.world.sampling import sample_within_limits
from ferl.world.scene import DEFAULT_SCENE


def _ferl(*args: str) -> subprocess.CompletedProcess:
    env = dict(os.environ, OMP_NUM_THREADS="1")
    return subprocess.run([sys.executable, "-m", "ferl.cli.main", *args], capture_output=True, text=True, env=env,
                          timeout=120)


@pytest.fixture(scope="module")
def trace_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("traces")
    rng = np.random.default_rng(0)
    for k in range(3):
        s = make_states(sample_within_limits(8, rng), DEFAULT_SCENE.objects)
        save_trace(d / f"t{k}.npz", FeatureTrace(s[np.argsort(-ground_truth("table", s))], feature="table", name=f"t{k}"))
    return d


@pytest.mark.slow
def test_learn_then_predict(trace_dir, tmp_path):
    model = tmp_path / "table.safetensors"
    r = _ferl("feature", "learn", "--traces", str(trace_dir), "--feature", "table", "--epochs", "2", "--seed", "3",
              "--out", str(model))
    assert r.returncode == 0, r.stderr
    summary = json.loads(r.stdout)
    assert summary["traces"] == 3 and summary["tuples"] == 3 * 28 + 2 * 3 * 5
    # the default space is chosen by cross-validation on held-out traces, recorded in the summary and the file
    assert set(summary["cv_scores"]) == {"rel-objects", "ee-rel", "27d", "9d"}
    assert summary["space"] in summary["cv_scores"]
    assert "epoch 2/2" in r.stderr and "[cv rel-objects] epoch 10/10" in r.stderr
    states = make_states(sample_within_limits(20, 1), DEFAULT_SCENE.objects)
    np.savez(tmp_path / "states.npz", states=states)
    assert main(["feature", "predict", str(model), "--states", str(tmp_path / "states.npz"), "--out", str(tmp_path / "v.npy")]) == 0
    values = np.load(tmp_path / "v.npy")
    assert values.shape == (20,)
    np.testing.assert_array_equal(values, LearnedFeature.load(model).predict(states))
    m = LearnedFeature.load(model)
    assert m.seed == 3 and m.config["epochs"] == 2 and len(m.provenance["trace_files"]) == 3
    assert m.selection["chosen"] == m.space == summary["space"] and m.config["space"] == "cv"


def test_learn_on_an_object_relative_space(trace_dir, tmp_path):
    model = tmp_path / "rel.safetensors"
    assert main(["feature", "learn", "--traces", str(trace_dir), "--feature", "table", "--epochs", "1",
                 "--space", "rel-objects", "--quiet", "--out", str(model)]) == 0
    m = LearnedFeature.load(model)
    assert m.space == "rel-objects" and m.indices == () and m.net.input_dim == 11


def test_learn_from_an_original_dataset_pickle_with_the_heuristic(dataset_dir, tmp_path):
    out = tmp_path / "laptop.safetensors"
    code = main(["feature", "learn", "--traces", str(dataset_dir / "traces_laptop.p"), "--feature", "laptop",
                 "--n-traces", "2", "--epochs", "1", "--space", "auto", "--quiet", "--out", str(out)])
    assert code == 0
    m = LearnedFeature.load(out)
    assert m.heuristic["chosen"] == m.space and m.provenance["traces"] == ["traces_laptop_000", "traces_laptop_001"]


def test_errors_are_reported_cleanly(trace_dir, tmp_path, capsys):
    assert main(["feature", "learn", "--traces", str(tmp_path / "none"), "--feature", "table", "--out", "x"]) == 1
    assert "no such file" in capsys.readouterr().err
    assert main(["feature", "learn", "--traces", str(trace_dir), "--feature", "table", "--n-traces", "9",
                 "--out", str(tmp_path / "m")]) == 1
    assert "--n-traces" in capsys.readouterr().err
    (tmp_path / "bad.safetensors").write_bytes(b"\x00" * 3)
    np.savez(tmp_path / "s.npz", states=np.zeros((2, 97)))
    assert main(["feature", "predict", str(tmp_path / "bad.safetensors"), "--states", str(tmp_path / "s.npz"),
                 "--out", str(tmp_path / "o.npy")]) == 1
    assert "bad.safetensors" in capsys.readouterr().err


def test_predict_rejects_bad_states_files(trace_dir, tmp_path, capsys):
    model = tmp_path / "m.safetensors"
    assert main(["feature", "learn", "--traces", str(trace_dir), "--feature", "table", "--epochs", "1", "--quiet",
                 "--out", str(model)]) == 0
    capsys.readouterr()
    np.savez(tmp_path / "wrong.npz", states=np.zeros((4, 36)))
    np.savez(tmp_path / "noname.npz", x=np.zeros((4, 97)))
    (tmp_path / "junk.npz").write_bytes(b"junk")
    for name, msg in (("wrong.npz", "(n, 97)"), ("noname.npz", "no array 'states'"), ("junk.npz", "junk.npz")):
        assert main(["feature", "predict", str(model), "--states", str(tmp_path / name), "--out", str(tmp_path / "o.npy")]) == 1
        assert msg in capsys.readouterr().err


def test_states_writes_the_npz_predict_takes_from_traces_or_a_session(trace_dir, tmp_path):
    from ferl.io.format import load_traces

    expected = np.concatenate([t.states for t in load_traces(trace_dir)])
    session = tmp_path / "session"
    session.mkdir()
    (session / "traces").symlink_to(trace_dir)
    for source in (trace_dir, session):
        out = tmp_path / f"{source.name}.npz"
        assert main(["feature", "states", "--from", str(source), "--out", str(out)]) == 0
        with np.load(out, allow_pickle=False) as z:
            np.testing.assert_array_equal(z["states"], expected)


def test_states_of_the_paper_test_set_and_bad_sources(tmp_path, capsys):
    from ferl.world.sampling import test_states

    out = tmp_path / "test.npz"
    assert main(["feature", "states", "--test-states", "50", "--seed", "2", "--out", str(out)]) == 0
    with np.load(out, allow_pickle=False) as z:
        np.testing.assert_array_equal(z["states"], test_states(50, seed=2))
    assert main(["feature", "states", "--from", str(tmp_path / "nothing"), "--out", str(out)]) == 1
    assert "--from" in capsys.readouterr().err
    (tmp_path / "empty").mkdir()
    assert main(["feature", "states", "--from", str(tmp_path / "empty"), "--out", str(out)]) == 1
    assert "no trace or trajectory files" in capsys.readouterr().err
