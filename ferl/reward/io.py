"""Reward files: one self-contained, versioned safetensors file per learned reward (no pickle).

Schema ``ferl.reward`` version ``1.0``. The safetensors header metadata holds ``format``,
``schema_version`` and ``reward``: UTF-8 JSON with ``kind`` (``linear`` or ``deep``), the feature
descriptions, ``objects`` (6,), ``info`` (learner, config, seed, demonstrations) and, for deep
rewards, the network shape. Tensors:

* ``weights`` (F,) float64 - the cost weights of a linear reward (see :mod:`ferl.reward.linear`);
* ``net.<name>`` - the reward network's ``state_dict`` of a deep reward;
* ``feature.<i>`` (uint8) - a learned feature's own safetensors file (:mod:`ferl.features.learned`),
  embedded byte for byte, so a reward file never refers to other files.

Ground-truth features are stored by name. :func:`load_reward` returns a :class:`LinearReward` or a
:class:`DeepReward`; both have ``state_cost`` and ``objects`` (what ``ferl plan`` needs) and
``predict_cost``. Readers accept any minor version of the same major; anything else raises
:class:`BadReward` naming the file and the problem. Writes are atomic (temp file, fsync, rename).
"""

from __future__ import annotations

import json
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors.torch import load, save

from ferl.errors import FerlError
from ferl.features.learned import BadModel, LearnedFeature
from ferl.fileio import safetensors_metadata, write_atomic
from ferl.jsonable import jsonable
from ferl.reward.deep_maxent import DeepReward, RewardNet
from ferl.reward.linear import GroundTruthFeature, LinearReward

FORMAT = "ferl.reward"
SCHEMA_VERSION = "1.0"


class BadReward(FerlError, ValueError):
    """A reward file is missing, truncated, of another schema version, or malformed."""


def _feature_entry(feature: Any, i: int, tensors: dict[str, torch.Tensor]) -> dict[str, Any]:
    if isinstance(feature, GroundTruthFeature):
        return {"type": "ground_truth", "name": feature.name}
    if isinstance(feature, LearnedFeature):
        with tempfile.TemporaryDirectory() as tmp:
            data = feature.save(Path(tmp) / "feature.safetensors").read_bytes()
        key = f"feature.{i}"
        tensors[key] = torch.frombuffer(bytearray(data), dtype=torch.uint8).clone()
        return {"type": "learned", "feature": feature.feature, "tensor": key}
    raise BadReward(f"feature {i}: cannot save a {type(feature).__name__} (ground-truth or learned features only)")


def _load_feature(entry: dict[str, Any], tensors: dict[str, torch.Tensor], path: Path) -> Any:
    kind = entry.get("type")
    if kind == "ground_truth":
        return GroundTruthFeature(str(entry["name"]))
    if kind == "learned":
        key = str(entry["tensor"])
        if key not in tensors:
            raise BadReward(f"{path}: missing tensor {key!r} of a learned feature")
        with tempfile.TemporaryDirectory() as tmp:
            f = Path(tmp) / "feature.safetensors"
            f.write_bytes(tensors[key].numpy().tobytes())
            try:
                return LearnedFeature.load(f)
            except BadModel as exc:
                raise BadReward(f"{path}: embedded feature {key!r}: {exc}") from None
    raise BadReward(f"{path}: unknown feature type {kind!r}")


def save_reward(path: str | Path, reward: LinearReward | DeepReward) -> Path:
    """Write ``reward`` to one safetensors file (see the module docstring); returns the path."""
    path = Path(path)
    tensors: dict[str, torch.Tensor] = {}
    if isinstance(reward, LinearReward):
        tensors["weights"] = torch.as_tensor(np.asarray(reward.weights, dtype=np.float64).copy())
        desc: dict[str, Any] = {"kind": "linear", "names": list(reward.names),
                                "features": [_feature_entry(f, i, tensors) for i, f in enumerate(reward.features)]}
    elif isinstance(reward, DeepReward):
        for k, v in reward.net.state_dict().items():
            tensors[f"net.{k}"] = v.detach().cpu().contiguous()
        desc = {"kind": "deep", "space": reward.space, "input_dim": reward.net.input_dim,
                "hidden": list(reward.net.hidden), "n_known": reward.net.n_known,
                "known": [_feature_entry(f, i, tensors) for i, f in enumerate(reward.known)]}
    else:
        raise BadReward(f"reward: expected a LinearReward or DeepReward, got {type(reward).__name__}")
    desc["objects"] = np.asarray(reward.objects, dtype=np.float64).tolist()
    desc["info"] = jsonable(reward.info)
    meta = {"format": FORMAT, "schema_version": SCHEMA_VERSION, "reward": json.dumps(desc)}
    return write_atomic(path, save(tensors, metadata=meta))


def load_reward(path: str | Path) -> LinearReward | DeepReward:
    """Read a file written by :func:`save_reward`; raises :class:`BadReward` naming the file and problem."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise FileNotFoundError(f"reward: no such file {str(path)!r}") from None
    except IsADirectoryError:
        raise BadReward(f"{path}: is a directory, not a reward file") from None
    meta = safetensors_metadata(data, path, FORMAT, SCHEMA_VERSION, "reward file", BadReward)
    try:
        tensors = load(data)
    except Exception as exc:  # safetensors raises its own error type
        raise BadReward(f"{path}: truncated or corrupt tensor data ({exc})") from None
    try:
        desc = json.loads(meta["reward"])
        objects = np.asarray(desc["objects"], dtype=np.float64)
        info = dict(desc.get("info") or {})
        if desc["kind"] == "linear":
            if "weights" not in tensors:
                raise BadReward(f"{path}: missing tensor 'weights'")
            features = tuple(_load_feature(e, tensors, path) for e in desc["features"])
            return LinearReward(features, tensors["weights"].numpy().astype(np.float64), objects, info)
        if desc["kind"] == "deep":
            net = RewardNet(int(desc["input_dim"]), tuple(int(h) for h in desc["hidden"]), int(desc["n_known"]))
            state = {k[len("net."):]: v for k, v in tensors.items() if k.startswith("net.")}
            try:
                net.load_state_dict(state, strict=True)
            except RuntimeError as exc:
                raise BadReward(f"{path}: network weights do not match the description ({exc})") from None
            net.eval()
            known = tuple(_load_feature(e, tensors, path) for e in desc.get("known", []))
            return DeepReward(net, str(desc["space"]), known, objects, info)
        raise BadReward(f"{path}: unknown reward kind {desc['kind']!r}")
    except BadReward:
        raise
    except (KeyError, TypeError, ValueError) as exc:
        raise BadReward(f"{path}: reward description is malformed ({type(exc).__name__}: {exc})") from None
