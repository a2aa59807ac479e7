"""Executors: where an experiment's jobs run (this process, local processes, Ray) does not change its results."""

from __future__ import annotations

import builtins
import os

import pytest

from ferl.experiments import features as features_experiment
from ferl.experiments.executor import ExecutorConfig, make_executor

_CONTEXT: dict[str, object] = {}


def _set_context(value: object) -> None:
    _CONTEXT["value"] = value


def _job(x: int) -> tuple[int, object, int]:
    """x squared, the worker's context and the worker's process id."""
    return x * x, _CONTEXT.get("value"), os.getpid()


def _fails(x: int) -> int:
    raise ValueError(f"job {x} failed")


@pytest.mark.parametrize("workers", [1, 2])
def test_local_jobs_return_in_order_with_the_context_set_in_every_worker(workers):
    with make_executor(ExecutorConfig(workers=workers), init=(_set_context, ("pools",))) as ex:
        out = ex.map(_job, list(range(6)))
    assert [o[0] for o in out] == [x * x for x in range(6)]
    assert all(o[1] == "pools" for o in out)
    assert (len({o[2] for o in out}) == 1 and out[0][2] == os.getpid()) if workers == 1 else out[0][2] != os.getpid()


@pytest.mark.parametrize("workers", [1, 2])
def test_a_job_error_is_raised_by_its_result(workers):
    with make_executor(ExecutorConfig(workers=workers)) as ex:
        fut = ex.submit(_fails, 3)
        with pytest.raises(ValueError, match="job 3 failed"):
            fut.result()


@pytest.mark.parametrize("kw, field", [({"kind": "slurm"}, "executor"), ({"workers": 0}, "workers"),
                                       ({"address": "auto"}, "address")])
def test_bad_executor_settings_are_rejected_by_name(kw, field):
    with pytest.raises(ValueError, match=field):
        ExecutorConfig(**kw)


def _untimed(value):
    """``value`` without its timings (``*_s`` and ``seconds`` keys, at any depth)."""
    if isinstance(value, dict):
        return {k: _untimed(v) for k, v in value.items() if not k.endswith("_s") and k != "seconds"}
    if isinstance(value, list):
        return [_untimed(v) for v in value]
    return value


def _comparable(results: dict) -> list[dict]:
    """Every run's numbers without its timings (wall-clock seconds differ from run to run)."""
    return _untimed(results["runs"])


@pytest.mark.slow
def test_an_experiment_on_ray_gives_the_results_of_a_local_run(tmp_path):
    ray = pytest.importorskip("ray")
    config = features_experiment.FeatureExperimentConfig.quick_config(features=("table",), n_values=(1, 3),
                                                                      study="all", lockstep=4)
    cache = tmp_path / "cache"
    local = features_experiment.run(config, tmp_path / "local", cache=cache, progress=lambda m: None,
                                    executor=ExecutorConfig(workers=2))
    own_print = builtins.print
    ray.init(num_cpus=2, include_dashboard=False)
    try:
        on_ray = features_experiment.run(config, tmp_path / "ray", cache=cache, progress=lambda m: None,
                                         executor=ExecutorConfig(kind="ray", workers=2))
    finally:
        ray.shutdown()
        builtins.print = own_print  # ray.init replaces it process-wide (the later tests pickle print)
    assert on_ray["executor"]["kind"] == "ray"
    assert len(local["runs"]) > 8
    assert _comparable(on_ray) == _comparable(local)
    assert on_ray["summary"] == local["summary"]
