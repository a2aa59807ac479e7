"""LearnedFeature: the three evaluation levels and the self-contained, versioned model file."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import save_file

from ferl.features.ground_truth import ground_truth
from ferl.features.learned import SCHEMA, SCHEMA_VERSION, BadModel, LearnedFeature
from ferl.features.traces import FeatureTrace
from ferl.features.training import TrainConfig, learn_feature
from ferl.robot.fk_torch import fk_torch
from ferl.state import make_states
from ferl.world.sampling import sample_within_limits
from ferl.world.scene import DEFAULT_SCENE


@pytest.fixture(scope="module")
def model() -> LearnedFeature:
    rng = np.random.default_rng(0)
    traces = []
    for k in range(3):
        s = make_states(sample_within_limits(10, rng), DEFAULT_SCENE.objects)
        traces.append(FeatureTrace(s[np.argsort(-ground_truth("laptop", s))], feature="laptop", name=f"t{k}"))
    return learn_feature(traces, "laptop", TrainConfig(hidden=(16, 16), epochs=3, heuristic_epochs=1), seed=2, space="auto")


@pytest.fixture(scope="module")
def states() -> np.ndarray:
    return make_states(sample_within_limits(50, 1), DEFAULT_SCENE.objects)


def test_save_load_round_trip_gives_identical_predictions(model, states, tmp_path):
    path = model.save(tmp_path / "m.safetensors")
    back = LearnedFeature.load(path)
    np.testing.assert_array_equal(back.predict(states), model.predict(states))
    assert (back.space, back.indices, back.normaliser, back.feature, back.seed) == (
        model.space, model.indices, model.normaliser, model.feature, model.seed)
    assert back.config == model.config and back.heuristic == model.heuristic and back.history == model.history
    assert back.provenance["traces"] == ["t0", "t1", "t2"] and back.provenance["model_file"] == str(path)


def test_round_trip_keeps_input_standardisation(states, tmp_path):
    rng = np.random.default_rng(1)
    s = make_states(sample_within_limits(12, rng), DEFAULT_SCENE.objects)
    trace = FeatureTrace(s[np.argsort(-ground_truth("table", s))], feature="table")
    m = learn_feature([trace], "table", TrainConfig(hidden=(8,), epochs=2, standardise_inputs=True), seed=0)
    assert m.net.standardise and torch.all(m.net.input_std > 0)
    v = m.predict(trace.states)  # the net standardises raw states as the trainer did
    assert v.min() == pytest.approx(0.0, abs=1e-5) and v.max() == pytest.approx(1.0, abs=1e-5)
    back = LearnedFeature.load(m.save(tmp_path / "std.safetensors"))
    assert back.net.standardise
    np.testing.assert_array_equal(back.predict(states), m.predict(states))


def test_file_is_safetensors_with_a_json_header_and_no_pickle(model, tmp_path):
    data = model.save(tmp_path / "m.safetensors").read_bytes()
    n = int.from_bytes(data[:8], "little")
    meta = json.loads(data[8 : 8 + n])["__metadata__"]
    assert meta["format"] == SCHEMA and meta["schema_version"] == SCHEMA_VERSION == "1.2"
    assert json.loads(meta["model"])["space"] == model.space
    assert b"\x80\x04\x95" not in data  # no pickle protocol-4 stream anywhere


def test_three_levels_agree_and_forward_is_differentiable(model, states):
    x = torch.from_numpy(states).requires_grad_(True)
    y = model.forward(x)
    assert y.shape == (50,) and y.dtype == torch.float64
    y.sum().backward()
    assert torch.isfinite(x.grad).all() and x.grad.abs().sum() > 0
    assert not model.predict_th(x).requires_grad
    np.testing.assert_allclose(model.predict(states), y.detach().numpy(), rtol=1e-6)
    # batch dimensions pass through
    assert model.predict(states.reshape(5, 10, 97)).shape == (5, 10)


def test_planner_gets_gradients_through_torch_kinematics(model):
    q = torch.tensor(sample_within_limits(4, 3), requires_grad=True)
    rot, pos = fk_torch(q)
    objects = torch.as_tensor(DEFAULT_SCENE.objects, dtype=q.dtype).expand(4, 6)
    s = torch.cat([q, rot.reshape(4, 63), pos.reshape(4, 21), objects], -1)
    model.forward(s).sum().backward()
    assert torch.isfinite(q.grad).all() and q.grad.abs().sum() > 0


def test_bad_states_are_rejected(model):
    with pytest.raises(ValueError, match="97"):
        model.predict(np.zeros((3, 36)))
    with pytest.raises(ValueError, match="NaN"):
        model.predict(np.full((2, 97), np.nan))


def test_truncated_file_is_rejected_naming_it(model, tmp_path):
    data = model.save(tmp_path / "m.safetensors").read_bytes()
    for cut in (4, 100, len(data) - 10):
        p = tmp_path / f"cut{cut}.safetensors"
        p.write_bytes(data[:cut])
        with pytest.raises(BadModel, match=f"cut{cut}.safetensors.*truncated"):
            LearnedFeature.load(p)


def _rewrite(lf: LearnedFeature, path: Path, **meta_changes) -> Path:
    tensors = {k: v.contiguous() for k, v in lf.net.state_dict().items()}
    meta = {"format": SCHEMA, "schema_version": "1.0", "model": json.dumps(lf._model_meta())}
    meta.update(meta_changes)
    save_file(tensors, str(path), metadata=meta)
    return path


def test_other_major_version_is_rejected_minor_accepted(model, tmp_path, states):
    with pytest.raises(BadModel, match="schema_version '2.0'"):
        LearnedFeature.load(_rewrite(model, tmp_path / "v2.safetensors", schema_version="2.0"))
    ok = LearnedFeature.load(_rewrite(model, tmp_path / "v11.safetensors", schema_version="1.1"))
    np.testing.assert_array_equal(ok.predict(states), model.predict(states))


def test_a_1_1_file_without_a_selection_record_still_loads(model, tmp_path, states):
    meta = model._model_meta()
    del meta["selection"]  # what version 1.1 wrote
    path = _rewrite(model, tmp_path / "old.safetensors", schema_version="1.1", model=json.dumps(meta))
    old = LearnedFeature.load(path)
    assert old.selection is None and old.space == model.space
    np.testing.assert_array_equal(old.predict(states), model.predict(states))


def test_the_cross_validated_choice_and_its_scores_are_saved_and_reload(tmp_path, states):
    rng = np.random.default_rng(3)
    traces = []
    for k in range(3):
        s = make_states(sample_within_limits(12, rng), DEFAULT_SCENE.objects)
        traces.append(FeatureTrace(s[np.argsort(-ground_truth("laptop", s))], feature="laptop", name=f"t{k}"))
    lf = learn_feature(traces, "laptop", TrainConfig(hidden=(8,), epochs=2, cv_epochs=1,
                                                     cv_candidates=("27d", "rel-objects")), seed=0)
    assert lf.selection["chosen"] == lf.space and set(lf.selection["scores"]) == {"27d", "rel-objects"}
    back = LearnedFeature.load(lf.save(tmp_path / "cv.safetensors"))
    assert back.selection == lf.selection and back.config["space"] == "cv"
    np.testing.assert_array_equal(back.predict(states), lf.predict(states))


def test_files_that_are_not_models_are_rejected(model, tmp_path):
    (tmp_path / "text.safetensors").write_text("hello, this is not a model at all")
    with pytest.raises(BadModel, match="text.safetensors"):
        LearnedFeature.load(tmp_path / "text.safetensors")
    with pytest.raises(BadModel, match="format is 'other'"):
        LearnedFeature.load(_rewrite(model, tmp_path / "other.safetensors", format="other"))
    save_file({"w": torch.zeros(2)}, str(tmp_path / "plain.safetensors"))
    with pytest.raises(BadModel, match="format is None"):
        LearnedFeature.load(tmp_path / "plain.safetensors")
    with pytest.raises(BadModel, match="malformed"):
        LearnedFeature.load(_rewrite(model, tmp_path / "meta.safetensors", model="{}"))
    with pytest.raises(BadModel, match="no such file"):
        LearnedFeature.load(tmp_path / "missing.safetensors")


def test_weights_that_do_not_match_the_description_are_rejected(model, tmp_path):
    meta = model._model_meta() | {"hidden": [8, 8]}
    with pytest.raises(BadModel, match="do not match"):
        LearnedFeature.load(_rewrite(model, tmp_path / "mismatch.safetensors", model=json.dumps(meta)))


def test_a_small_file_declaring_huge_layers_is_refused_before_allocation(model, tmp_path):
    """Defect 4: a 25 KB file declaring 20000 x 20000 layers used to allocate 1.8 GB before failing."""
    m = model._model_meta()
    for hidden, why in (([20000, 20000], "at most"), ([4096, 4096], "weights")):
        p = _rewrite(model, tmp_path / f"big{hidden[0]}.safetensors", model=json.dumps(dict(m, hidden=hidden)))
        assert p.stat().st_size < 100_000
        with pytest.raises(BadModel, match=why):
            LearnedFeature.load(p)
