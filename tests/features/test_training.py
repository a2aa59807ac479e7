"""Feature learning (Alg. 1) and the subspace heuristic (App. B.3)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from ferl.features.evaluation import evaluate, spearman
from ferl.features.ground_truth import ground_truth
from ferl.features.pairs import TupleDataset
from ferl.features.subspace import select_subspace
from ferl.features.traces import FeatureTrace, InvalidTrace
from ferl.features.engine import FusedAdam, plan_epoch
from ferl.features.training import TrainConfig, learn_feature
from ferl.state import make_states
from ferl.world.sampling import sample_within_limits, test_states
from ferl.world.scene import DEFAULT_SCENE

TINY = TrainConfig(hidden=(16, 16), epochs=3, heuristic_epochs=2, space="36d")  # the paper's training path


def synthetic_traces(n_traces: int, n_states: int = 12, feature: str = "table", seed: int = 0,
                     relative: bool = False) -> list[FeatureTrace]:
    """Random arm states sorted high -> low by the ground truth (exactly monotone traces)."""
    rng = np.random.default_rng(seed)
    out = []
    for k in range(n_traces):
        s = make_states(sample_within_limits(n_states, rng), DEFAULT_SCENE.objects)
        s = s[np.argsort(-ground_truth(feature, s), kind="stable")]
        v0, vn = (0.8, 0.1) if relative and k % 2 else (1.0, 0.0)
        out.append(FeatureTrace(s, v0=v0, vn=vn, feature=feature, name=f"syn{k}"))
    return out


def _weights(model):
    return {k: v.clone() for k, v in model.net.state_dict().items()}


@pytest.mark.parametrize("trainer", ["compiled", "fast"])
def test_kernel_trainers_take_the_same_steps_as_autograd_with_torch_adam(trainer):
    traces = synthetic_traces(3, relative=True)
    cfg = dataclasses.replace(TINY, hidden=(32, 32), epochs=4, trainer=trainer)
    fast = learn_feature(traces, "table", cfg, seed=3)
    ref = learn_feature(traces, "table", dataclasses.replace(cfg, trainer="torch"), seed=3)
    for k, v in _weights(ref).items():
        torch.testing.assert_close(_weights(fast)[k], v, rtol=1e-4, atol=1e-5)
    np.testing.assert_allclose(fast.history, ref.history, rtol=1e-5)
    np.testing.assert_allclose(fast.normaliser, ref.normaliser, rtol=1e-5)


@pytest.mark.parametrize("kernel, lr", [("fused", 1e-3), ("fused", 3e-2), ("numpy", 1e-3)])
def test_flat_adam_equals_torch_adam(kernel, lr):
    # (the fused kernel's per-step bias corrections are tabulated per (lr, betas, eps) and process:
    # a second learning rate must get its own)
    rng = np.random.default_rng(0)
    theta = rng.normal(size=300).astype(np.float32)
    grad = np.zeros_like(theta)
    ours = FusedAdam(theta, grad, lr=lr, weight_decay=1e-3)
    if kernel == "numpy":
        ours._fused = None  # the fallback for a torch without the fused kernel
    p = torch.nn.Parameter(torch.from_numpy(theta.copy()))
    ref = torch.optim.Adam([p], lr=lr, weight_decay=1e-3)
    for _ in range(50):
        g = rng.normal(size=300).astype(np.float32)
        grad[:] = g
        ours()
        p.grad = torch.from_numpy(g.copy())
        ref.step()
    np.testing.assert_allclose(theta, p.detach().numpy(), rtol=1e-5, atol=1e-7)


def test_epoch_plan_reconstructs_every_batch_of_the_permutation():
    data = TupleDataset.from_traces(synthetic_traces(3, 9))
    perm = np.random.default_rng(0).permutation(data.n_tuples)
    plan = plan_epoch(data, perm, 32)
    assert plan.n_batches == -(-data.n_tuples // 32) and plan.count.sum() == data.n_tuples
    tuples = data.tuples[perm]
    for b in range(plan.n_batches):
        u = plan.unique[plan.starts[b] : plan.starts[b + 1]]
        assert len(np.unique(u)) == len(u)  # each state once per batch
        n = plan.count[b]
        rows = tuples[32 * b : 32 * b + n]
        np.testing.assert_array_equal(u[plan.ia[b, :n]], rows[:, 0])
        np.testing.assert_array_equal(u[plan.ib[b, :n]], rows[:, 1])
        np.testing.assert_array_equal(plan.is_eq[b, :n], data.is_equivalence[perm][32 * b : 32 * b + n])
    assert not plan.valid[-1, plan.count[-1] :].any()


def test_planning_an_epoch_in_chunks_takes_exactly_the_same_steps(monkeypatch):
    import ferl.features.engine as engine

    traces = synthetic_traces(3, 10)
    whole = learn_feature(traces, "table", TINY, seed=4)
    monkeypatch.setattr(engine, "CHUNK_BATCHES", 2)  # 64-tuple chunks instead of 1024 batches
    chunked = learn_feature(traces, "table", TINY, seed=4)
    assert all(torch.equal(v, _weights(chunked)[k]) for k, v in _weights(whole).items())
    assert chunked.history == whole.history


def test_fit_on_given_inputs_trains_the_same_network_as_learn_feature():
    from ferl.features.training import fit_inputs
    from ferl.state import SUBSPACES

    traces = synthetic_traces(2, 9)
    m = learn_feature(traces, "table", TINY, seed=6, space="27d")
    data = TupleDataset.from_traces(traces)
    fit = fit_inputs(SUBSPACES["27d"](data.states), data, TINY, seed=6)
    assert all(torch.equal(v, fit.net.state_dict()[k]) for k, v in _weights(m).items())
    assert fit.normaliser == m.normaliser and fit.history == m.history
    with pytest.raises(ValueError, match="inputs"):
        fit_inputs(np.zeros((3, 5)), data, TINY)


def test_same_seed_same_weights_other_seed_other_weights_no_global_rng():
    traces = synthetic_traces(2)
    torch_state, np_state = torch.random.get_rng_state(), np.random.get_state()[1].copy()
    a = learn_feature(traces, "table", TINY, seed=7)
    b = learn_feature(traces, "table", TINY, seed=7)
    c = learn_feature(traces, "table", TINY, seed=8)
    assert all(torch.equal(v, _weights(b)[k]) for k, v in _weights(a).items())
    assert not all(torch.equal(v, _weights(c)[k]) for k, v in _weights(a).items())
    assert torch.equal(torch.random.get_rng_state(), torch_state)
    assert np.array_equal(np.random.get_state()[1], np_state)


def test_progress_reports_every_epoch_and_the_model_records_its_training():
    seen = []
    traces = synthetic_traces(2)
    m = learn_feature(traces, "table", TINY, seed=0, progress=seen.append)
    assert [d["epoch"] for d in seen] == [1, 2, 3] and all(d["phase"] == "train" for d in seen)
    assert [d["loss"] for d in seen] == m.history
    assert m.space == "36d" and m.feature == "table" and m.seed == 0 and m.heuristic is None
    assert m.provenance["traces"] == ["syn0", "syn1"] and m.provenance["n_ordered"] == 2 * 66
    assert m.config["epochs"] == 3 and m.config["lam"] == 10.0
    # normalised by the min / max over the training states
    v = m.predict(np.concatenate([t.states for t in traces]))
    assert v.min() == pytest.approx(0.0, abs=1e-6) and v.max() == pytest.approx(1.0, abs=1e-6)


@pytest.mark.parametrize("n", [1, 2, 3])
def test_subspace_heuristic_runs_for_few_traces_and_records_its_choice(n):
    traces = synthetic_traces(n, 10, feature="coffee", seed=n)
    seen = []
    m = learn_feature(traces, "coffee", TINY, seed=1, space="auto", progress=seen.append)
    h = m.heuristic
    assert h["chosen"] == m.space and m.space in ("9d", "27d")
    assert set(h["losses"]) == {"9d", "27d"} and all(np.isfinite(list(h["losses"].values())))
    assert h["losses"][h["chosen"]] == min(h["losses"].values())
    for c in ("9d", "27d"):  # Eq. 6 mean = weighted mix of its parts; one trace -> no equivalence tuples
        parts = (h["ordered_losses"][c], 10 * h["equivalence_losses"][c])
        assert min(parts) - 1e-9 <= h["losses"][c] <= max(parts) + 1e-9
        assert (h["equivalence_losses"][c] == 0.0) == (n == 1)
    assert h["split"] == ("interleaved" if n == 1 else "traces")
    assert len(h["test_traces"]) == max(1, n // 2) and h["epochs"] == 2
    assert m.net.input_dim == (9 if m.space == "9d" else 27)
    phases = [d["phase"] for d in seen]
    assert phases.count("heuristic") == 2 * 2 and phases.count("train") == 3


def test_subspace_heuristic_takes_any_candidates_and_is_deterministic():
    traces = synthetic_traces(4, 8, feature="laptop")
    cfg = dataclasses.replace(TINY, heuristic_candidates=("6d-laptop", "9d", "6d-human"))
    r1, run = select_subspace(traces, cfg, seed=5)
    r2, _ = select_subspace(traces, cfg, seed=5)
    assert r1 == r2 and set(r1.losses) == {"6d-laptop", "9d", "6d-human"}
    assert len(run.history) == cfg.heuristic_epochs  # the chosen network, ready to continue


def test_relative_values_place_partial_starts_inside_the_range():
    """Traces that start at half the range (v0 = 0.5) end up about half-way up the learned feature."""
    full = synthetic_traces(6, 12, seed=4)
    half = []
    for k, t in enumerate(synthetic_traces(6, 12, seed=5)):
        s = t.states[ground_truth("table", t.states) < 0.5 * ground_truth("table", full[0].states).max()]
        if len(s) >= 2:
            half.append(FeatureTrace(s, v0=0.5, feature="table", name=f"half{k}"))
    cfg = dataclasses.replace(TINY, hidden=(32, 32), epochs=40)
    m = learn_feature(full + half, "table", cfg, seed=0)
    starts_full = m.predict(np.stack([t.states[0] for t in full]))
    starts_half = m.predict(np.stack([t.states[0] for t in half]))
    assert starts_full.mean() > 0.8 and 0.25 < starts_half.mean() < 0.75


@pytest.mark.slow
def test_learned_laptop_feature_from_real_traces_beats_random_and_ranks_held_out_traces(dataset_dir):
    from ferl.io.dataset import read_dataset_traces

    traces = read_dataset_traces(dataset_dir / "traces_laptop.p")
    m = learn_feature(traces[:10], "laptop", TrainConfig(), seed=0)
    assert evaluate(m, test_states(2000, seed=1)) < 0.5
    rho = [spearman(m.predict(t.states), ground_truth("laptop", t.states)) for t in traces[10:]]
    assert np.mean(rho) > 0.8


@pytest.mark.parametrize(
    "traces, feature, match",
    [
        ([], "table", "at least one"),
        (["not a trace"], "table", r"traces\[0\]"),
        (synthetic_traces(1), "coffee", "teaches feature 'table'"),
        (synthetic_traces(1), "", "feature"),
    ],
)
def test_bad_traces_are_rejected(traces, feature, match):
    with pytest.raises((InvalidTrace, ValueError), match=match):
        learn_feature(traces, feature, TINY)


def test_bad_settings_are_rejected():
    traces = synthetic_traces(1)
    with pytest.raises(ValueError, match="space"):
        learn_feature(traces, "table", TINY, space="12d")
    with pytest.raises(ValueError, match="seed"):
        learn_feature(traces, "table", TINY, seed=-1)
    for bad in ({"epochs": 0}, {"lr": 0.0}, {"hidden": ()}, {"trainer": "jax"}, {"heuristic_candidates": ("9d",)}):
        with pytest.raises(ValueError, match=next(iter(bad))):
            TrainConfig(**bad)
    with pytest.raises(InvalidTrace, match="4 states"):
        learn_feature(synthetic_traces(1, 3), "table", TINY, space="auto")
