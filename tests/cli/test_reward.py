"""``ferl reward demos|learn|eval`` (through ``ferl``'s entry point, in process) and ``ferl plan --reward``
with a learned reward file (a real process)."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from ferl.reward.io import load_reward
from ferl.reward.linear import LinearReward

FAST = ["--planner-iterations", "8"]


class Result:
    def __init__(self, returncode: int, stdout: str, stderr: str) -> None:
        self.returncode, self.stdout, self.stderr = returncode, stdout, stderr


def ferl(*args: str, cwd, check: bool = True) -> Result:
    """Run ``ferl ARGS`` in process (the console script's ``main``), capturing its output."""
    import contextlib
    import io

    from ferl.cli.main import main

    out, err = io.StringIO(), io.StringIO()
    old = os.getcwd()
    os.chdir(cwd)
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            rc = main(list(args))
    finally:
        os.chdir(old)
    if check:
        assert rc == 0, err.getvalue()
    return Result(rc, out.getvalue(), err.getvalue())


@pytest.fixture(scope="module")
def workdir(tmp_path_factory):
    d = tmp_path_factory.mktemp("cli_reward")
    ferl("reward", "demos", "--gt", "gt:table=10,coffee=10", "--n-demos", "3", *FAST, "--out", "demos", cwd=d)
    return d


@pytest.mark.slow
def test_demos_learn_eval_plan(workdir):
    assert len(list((workdir / "demos").glob("*.npz"))) == 3
    out = ferl("reward", "learn", "--features", "gt:table", "gt:coffee", "--demos", "demos", "--out", "r.reward",
               "--iterations", "3", *FAST, cwd=workdir)
    summary = json.loads(out.stdout)
    assert set(summary["weights"]) == {"table", "coffee"} and summary["n_demos"] == 3
    assert "iteration 3/3" in out.stderr  # progress on stderr
    reward = load_reward(workdir / "r.reward")
    assert isinstance(reward, LinearReward) and reward.info["learner"] == "offline_ferl"

    ra = json.loads(ferl("reward", "eval", "r.reward", "--metric", "reward-accuracy", "--gt", "gt:table=10,coffee=10",
                         "--states", "300", cwd=workdir).stdout)
    assert 0.0 <= ra["mse"] < 0.1
    ba = json.loads(ferl("reward", "eval", "r.reward", "--metric", "behavior-accuracy", "--gt", "gt:table=10,coffee=10",
                         "--pairs", "2", "--states", "300", *FAST, cwd=workdir).stdout)
    assert len(ba["ratios"]) == 2 and ba["ratio_mean"] > 0.5
    tp = json.loads(ferl("reward", "eval", "r.reward", "--metric", "test-probability", "--gt", "gt:table=10,coffee=10",
                         "--pairs", "2", "--samples", "2", "--states", "300", *FAST, cwd=workdir).stdout)
    assert 0.0 < tp["probability_mean"] <= 1.0 and tp["beta"] >= 0.0

    p = subprocess.run([sys.executable, "-m", "ferl.cli.main", "plan", "--reward", "r.reward", "--start",
                        "3,3,3,3,3,3,3", "--goal", "3.5,3,3,3,3,3,3", "--iterations", "5"], cwd=workdir,
                       env={**os.environ, "OMP_NUM_THREADS": "1"}, capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    planned = json.loads(p.stdout)
    assert len(planned["q"]) == 41 and planned["objects"] == reward.objects.tolist()


@pytest.mark.slow
def test_deep_maxent_from_the_command_line(workdir):
    out = ferl("reward", "learn", "--method", "meirl", "--demos", "demos", "--out", "d.reward", "--iterations", "1",
               *FAST, cwd=workdir)
    assert json.loads(out.stdout)["method"] == "meirl"
    assert load_reward(workdir / "d.reward").info["learner"] == "deep_maxent"


@pytest.mark.parametrize("args, message", [
    (["reward", "learn", "--demos", "demos", "--out", "x.reward"], "offline FERL needs at least one feature"),
    (["reward", "learn", "--features", "nofile", "--demos", "demos", "--out", "x.reward"], "no such file 'nofile'"),
    (["reward", "learn", "--features", "gt:table", "--demos", "nowhere", "--out", "x.reward"], "does not exist"),
    (["reward", "eval", "missing.reward", "--metric", "reward-accuracy", "--gt", "gt:table=1"], "no such file"),
    (["reward", "demos", "--gt", "gt:teapot=1", "--out", "d2"], "unknown ground-truth feature 'teapot'"),
    (["reward", "demos", "--gt", "gt:table=1", "--n-demos", "0", "--out", "d2"], "--n-demos: expected a positive integer"),
])
def test_bad_input_gives_a_clean_error(workdir, args, message):
    p = ferl(*args, cwd=workdir, check=False)
    assert p.returncode == 1
    assert message in p.stderr and "Traceback" not in p.stderr
