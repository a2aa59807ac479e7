"""Lockstep feature learning: many networks at once, each taking the steps it takes alone."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from ferl.features.ground_truth import ground_truth
from ferl.features.lockstep import FeatureJob, learn_features_lockstep, run_lockstep
from ferl.features.pairs import NoTuples
from ferl.features.traces import FeatureTrace, InvalidTrace
from ferl.features.training import TrainConfig, learn_feature
from ferl.state import make_states
from ferl.world.sampling import sample_within_limits
from ferl.world.scene import DEFAULT_SCENE

TINY = TrainConfig(hidden=(16, 16), epochs=3, heuristic_epochs=2)


def traces_for(n_traces: int, n_states: int = 12, feature: str = "table", seed: int = 0) -> list[FeatureTrace]:
    """Random arm states sorted high -> low by the ground truth; every other trace with relative values."""
    rng = np.random.default_rng(seed)
    out = []
    for k in range(n_traces):
        s = make_states(sample_within_limits(n_states, rng), DEFAULT_SCENE.objects)
        s = s[np.argsort(-ground_truth(feature, s), kind="stable")]
        v0, vn = (0.8, 0.1) if k % 2 else (1.0, 0.0)
        out.append(FeatureTrace(s, v0=v0, vn=vn, feature=feature, name=f"syn{k}"))
    return out


def mixed_jobs() -> list[FeatureJob]:
    """Jobs that differ in everything lockstep has to pad or group: input width (9, 27, 36), number of
    traces (so tuples and batches per epoch), epochs, learning rate, the heuristic (two phases)."""
    jobs = []
    for k, (n, space, epochs) in enumerate([(1, "36d", 3), (2, "9d", 2), (3, "27d", 4), (2, "auto", 3), (4, "36d", 1)]):
        cfg = dataclasses.replace(TINY, epochs=epochs, lr=1e-3 * (1 + k % 2))
        jobs.append(FeatureJob(traces_for(n, seed=k), "table", cfg, seed=10 + k, space=space))
    return jobs


def alone(job: FeatureJob):
    return learn_feature(list(job.traces), job.feature, job.config, job.seed, job.space)


def weights(model) -> dict[str, torch.Tensor]:
    return {k: v.clone() for k, v in model.net.state_dict().items()}


def test_each_network_takes_the_steps_it_takes_alone():
    jobs = mixed_jobs()
    together = learn_features_lockstep(jobs)
    for job, ours in zip(jobs, together):
        ref = alone(job)
        assert ours.space == ref.space and (ours.heuristic is None) == (ref.heuristic is None)
        for k, v in weights(ref).items():
            torch.testing.assert_close(weights(ours)[k], v, rtol=1e-4, atol=1e-5)
        np.testing.assert_allclose(ours.history, ref.history, rtol=1e-5)
        np.testing.assert_allclose(ours.normaliser, ref.normaliser, rtol=1e-5)
        assert ours.seed == ref.seed and ours.config == ref.config and ours.provenance == ref.provenance


def test_the_heuristic_chooses_as_alone_and_records_the_same_losses():
    jobs = [FeatureJob(traces_for(4, seed=s), "table", TINY, seed=s, space="auto") for s in range(3)]
    for job, ours in zip(jobs, learn_features_lockstep(jobs)):
        ref = alone(job)
        assert ours.space == ref.space
        assert ours.heuristic["chosen"] == ref.heuristic["chosen"]
        for c, v in ref.heuristic["losses"].items():
            assert ours.heuristic["losses"][c] == pytest.approx(v, rel=1e-5)


def test_in_float64_a_network_trains_exactly_the_same_with_or_without_company():
    jobs = mixed_jobs()
    together = learn_features_lockstep(jobs, dtype="float64")
    for i, job in enumerate(jobs):
        (solo,) = learn_features_lockstep([job], dtype="float64")
        for k, v in weights(solo).items():
            assert torch.equal(weights(together[i])[k], v), (i, k)
        assert together[i].history == solo.history


def test_float64_training_agrees_with_the_float32_trainer_to_float32_rounding():
    job = mixed_jobs()[2]
    (ours,) = learn_features_lockstep([job], dtype="float64")
    ref = alone(job)
    for k, v in weights(ref).items():
        torch.testing.assert_close(weights(ours)[k], v, rtol=1e-4, atol=1e-5)


def test_waves_give_the_same_networks_as_one_wave():
    jobs = mixed_jobs()
    one = learn_features_lockstep(jobs, dtype="float64")
    waves = learn_features_lockstep(jobs, dtype="float64", max_networks=2)
    for a, b in zip(one, waves):
        for k, v in weights(a).items():
            assert torch.equal(weights(b)[k], v)


def test_any_function_that_learns_features_runs_in_lockstep():
    """A cross-validation-like function: two candidate trainings, then a final one, per call."""
    def select_then_train(seed: int):
        tr = traces_for(3, seed=seed)
        short = dataclasses.replace(TINY, epochs=2)
        cands = {s: learn_feature(tr[:2], "table", short, seed, space=s) for s in ("9d", "27d")}
        best = min(cands, key=lambda s: cands[s].history[-1])
        return best, learn_feature(tr, "table", TINY, seed, space=best)

    together = run_lockstep([lambda s=s: select_then_train(s) for s in range(3)])
    for s, (best, model) in enumerate(together):
        ref_best, ref = select_then_train(s)
        assert best == ref_best
        np.testing.assert_allclose(model.history, ref.history, rtol=1e-5)


def test_progress_reports_every_epoch_as_alone():
    seen_alone, seen_lock = [], []
    traces = traces_for(2)
    learn_feature(traces, "table", TINY, seed=1, progress=seen_alone.append)
    run_lockstep([lambda: learn_feature(traces, "table", TINY, seed=1, progress=seen_lock.append)])
    assert [(p["phase"], p["epoch"], p["epochs"]) for p in seen_lock] == [(p["phase"], p["epoch"], p["epochs"]) for p in seen_alone]
    np.testing.assert_allclose([p["loss"] for p in seen_lock], [p["loss"] for p in seen_alone], rtol=1e-5)


def test_autograd_trainer_jobs_train_alone_exactly():
    job = FeatureJob(traces_for(2), "table", dataclasses.replace(TINY, trainer="torch"), seed=4)
    (ours,) = learn_features_lockstep([job])
    for k, v in weights(alone(job)).items():
        assert torch.equal(weights(ours)[k], v)


def test_a_failing_job_raises_its_own_error_and_the_others_can_be_returned():
    level = FeatureTrace(traces_for(1)[0].states, v0=0.5, vn=0.5, feature="table", name="level")
    jobs = [FeatureJob(traces_for(2), "table", TINY, seed=0), FeatureJob([level], "table", TINY, seed=0),
            FeatureJob(traces_for(2, feature="table"), "coffee", TINY, seed=0)]
    with pytest.raises(NoTuples):
        learn_features_lockstep(jobs)
    out = run_lockstep([lambda j=j: alone(j) for j in jobs], return_exceptions=True)
    assert isinstance(out[1], NoTuples) and isinstance(out[2], InvalidTrace)
    np.testing.assert_allclose(out[0].history, alone(jobs[0]).history, rtol=1e-5)


@pytest.mark.parametrize("kw, field", [({"dtype": "float16"}, "dtype"), ({"device": "tpu"}, "device"),
                                       ({"max_networks": 0}, "max_networks")])
def test_bad_options_are_rejected_by_name(kw, field):
    with pytest.raises(ValueError, match=field):
        learn_features_lockstep([FeatureJob(traces_for(1), "table", TINY)], **kw)


def test_jobs_must_be_feature_jobs():
    with pytest.raises(ValueError, match=r"jobs\[0\]"):
        learn_features_lockstep([("traces", "table")])


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_on_cuda_the_networks_match_the_cpu_trainer():
    jobs = mixed_jobs()
    for job, ours in zip(jobs, learn_features_lockstep(jobs, device="cuda")):
        np.testing.assert_allclose(ours.history, alone(job).history, rtol=1e-4)


def test_an_input_width_with_many_networks_trains_in_its_own_group_with_the_same_steps():
    jobs = [FeatureJob(traces_for(2, seed=k), "table", TINY, seed=k, space="9d") for k in range(17)]
    jobs += [FeatureJob(traces_for(2, seed=50), "table", TINY, seed=50, space="36d")]
    together = learn_features_lockstep(jobs, dtype="float64")
    for i in (0, 16, 17):
        (solo,) = learn_features_lockstep([jobs[i]], dtype="float64")
        for k, v in weights(solo).items():
            assert torch.equal(weights(together[i])[k], v), (i, k)
