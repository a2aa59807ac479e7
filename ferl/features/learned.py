"""A learned feature: network + input subspace + min/max normaliser, saved as ONE safetensors file.

File format (schema ``ferl.learned_feature``, version ``1.1``): a safetensors file whose tensors
are the network's ``state_dict`` (float32) and whose header metadata holds ``format``,
``schema_version`` and ``model``: UTF-8 JSON with feature name, input space name and indices
(empty for an object-relative space of :mod:`ferl.features.spaces`, which version 1.1 added),
hidden sizes, normaliser, training config, seed, provenance (trace names and files), the
subspace-heuristic record, the input-space selection record (``selection``: the ``cv`` choice and
every candidate's held-out score, added in 1.2; absent in older files, read as None) and the
per-epoch training loss. No pickle. Readers accept any minor
version of the same major; anything else raises :class:`BadModel` naming the file.

Three levels, as in reward-learning libraries: :meth:`LearnedFeature.forward` (torch, with
gradients, for the planner), :meth:`predict_th` (torch, no gradients) and :meth:`predict` (numpy).
Outputs are normalised by the min / max of the network over its training states, so they lie in
[0, 1] on the training data (and roughly so elsewhere).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors.torch import load, save

from ferl.errors import FerlError
from ferl.features.network import FeatureNet
from ferl.fileio import safetensors_metadata, write_atomic
from ferl.features.spaces import input_space
from ferl.state import STATE_DIM

SCHEMA = "ferl.learned_feature"
SCHEMA_VERSION = "1.2"
MAX_LAYERS = 16
"""Most hidden layers a model file may declare."""
MAX_LAYER_SIZE = 4096
"""Most units per hidden layer a model file may declare (checked before anything is allocated)."""


class BadModel(FerlError, ValueError):
    """A learned-feature file is truncated, corrupt, of another schema version, or not a model."""


@dataclass(eq=False)
class LearnedFeature:
    """A trained feature network phi_psi with everything needed to use and reproduce it."""

    net: FeatureNet
    """The network on the input subspace (un-normalised output)."""
    space: str
    """Name of the input space (``ferl.state.SUBSPACES`` or an object-relative space of :mod:`ferl.features.spaces`)."""
    indices: tuple[int, ...]
    """Raw-state indices of a plain subspace (stored, so a file is self-contained); empty for an
    object-relative space, whose inputs ``ferl.features.spaces.input_space(space)`` computes."""
    normaliser: tuple[float, float]
    """(min, max) of the network's output over all training states."""
    feature: str = ""
    """Name of the feature taught by the traces."""
    config: dict[str, Any] = field(default_factory=dict)
    """The training configuration (``dataclasses.asdict(TrainConfig)``)."""
    seed: int = 0
    provenance: dict[str, Any] = field(default_factory=dict)
    """Trace names and files, numbers of traces, states and tuples."""
    heuristic: dict[str, Any] | None = None
    """Record of the subspace heuristic (App. B.3) when it chose ``space``; else None."""
    selection: dict[str, Any] | None = None
    """Record of the cross-validated space selection (``space="cv"``, :mod:`ferl.features.selection`):
    ``chosen``, per-candidate held-out ranking ``scores``, folds; else None."""
    history: list[float] = field(default_factory=list)
    """Mean training loss per epoch of the final training."""

    def __post_init__(self) -> None:
        self.indices = tuple(int(i) for i in self.indices)
        self._transform = None
        if not self.indices:
            try:
                space = input_space(self.space)
            except KeyError:
                raise ValueError(f"space: {self.space!r} is not a known input space and no indices are given") from None
            if space.indices is not None or space.dim != self.net.input_dim:
                raise ValueError(f"space: {self.space!r} gives {space.dim} inputs (indices needed: "
                                 f"{space.indices is not None}) for a network of input size {self.net.input_dim}")
            self._transform = space
        elif len(self.indices) != self.net.input_dim:
            raise ValueError(f"indices: {len(self.indices)} indices for a network of input size {self.net.input_dim}")
        if any(not 0 <= i < STATE_DIM for i in self.indices):
            raise ValueError(f"indices: must lie in [0, {STATE_DIM}), got {self.indices}")
        lo, hi = (float(v) for v in self.normaliser)
        if not (np.isfinite(lo) and np.isfinite(hi)) or hi < lo:
            raise ValueError(f"normaliser: expected finite (min, max) with min <= max, got {self.normaliser}")
        self.normaliser = (lo, hi)
        self._index = torch.tensor(self.indices, dtype=torch.long)
        self.net.eval()

    # ---- evaluation ----------------------------------------------------------------------
    def inputs(self, states: torch.Tensor) -> torch.Tensor:
        """(..., 97) -> (..., input_dim) network inputs (the subspace, or the object-relative transform)."""
        if states.shape[-1] != STATE_DIM:
            raise ValueError(f"states: expected last dimension {STATE_DIM}, got shape {tuple(states.shape)}")
        p = next(self.net.parameters())
        if self._transform is not None:
            return self._transform(states).to(p.dtype)
        return states.index_select(-1, self._index.to(states.device)).to(p.dtype)

    def raw(self, states: torch.Tensor) -> torch.Tensor:
        """(..., 97) -> (...) un-normalised network output (differentiable)."""
        return self.net(self.inputs(states))

    def forward(self, states: torch.Tensor) -> torch.Tensor:
        """(..., 97) -> (...) normalised feature values, differentiable w.r.t. ``states``; dtype of ``states``."""
        lo, hi = self.normaliser
        y = (self.raw(states) - lo) / max(hi - lo, 1e-12)
        return y.to(states.dtype) if states.dtype.is_floating_point else y

    __call__ = forward

    def predict_th(self, states: torch.Tensor) -> torch.Tensor:
        """Normalised values without gradients."""
        with torch.no_grad():
            return self.forward(states)

    def predict(self, states: np.ndarray) -> np.ndarray:
        """(n, 97) numpy -> (n,) float64 normalised values."""
        a = np.asarray(states, dtype=np.float64)
        if a.ndim < 1 or a.shape[-1] != STATE_DIM:
            raise ValueError(f"states: expected shape (..., {STATE_DIM}), got {a.shape}")
        if not np.all(np.isfinite(a)):
            raise ValueError("states: contains NaN or infinite values")
        if not a.flags.writeable:
            a = a.copy()
        return self.predict_th(torch.from_numpy(a)).numpy().astype(np.float64)

    # ---- persistence -----------------------------------------------------------------------
    def _model_meta(self) -> dict[str, Any]:
        return {
            "feature": self.feature,
            "space": self.space,
            "indices": list(self.indices),
            "input_dim": self.net.input_dim,
            "hidden": list(self.net.hidden),
            "standardise": self.net.standardise,
            "normaliser": list(self.normaliser),
            "config": self.config,
            "seed": self.seed,
            "provenance": self.provenance,
            "heuristic": self.heuristic,
            "selection": self.selection,
            "history": list(self.history),
        }

    def save(self, path: str | Path) -> Path:
        """Write one self-contained safetensors file, durably (:func:`ferl.fileio.write_atomic`)."""
        tensors = {k: v.detach().cpu().contiguous() for k, v in self.net.state_dict().items()}
        meta = {"format": SCHEMA, "schema_version": SCHEMA_VERSION, "model": json.dumps(self._model_meta())}
        return write_atomic(path, save(tensors, metadata=meta))

    @classmethod
    def load(cls, path: str | Path) -> "LearnedFeature":  # noqa: C901 - one check after another
        """Read a file written by :meth:`save`; raises :class:`BadModel` naming the file and problem."""
        path = Path(path)
        try:
            data = path.read_bytes()
        except FileNotFoundError:
            raise BadModel(f"{path}: no such file") from None
        except OSError as exc:
            raise BadModel(f"{path}: cannot be read ({exc})") from None
        meta = safetensors_metadata(data, path, SCHEMA, SCHEMA_VERSION, "learned-feature file", BadModel)
        try:
            m = json.loads(meta["model"])
            input_dim, hidden = int(m["input_dim"]), tuple(int(h) for h in m["hidden"])
            _check_size(path, input_dim, hidden, len(data))
            net = FeatureNet(input_dim, hidden, bool(m.get("standardise", False)))
        except (KeyError, TypeError, ValueError, RecursionError) as exc:
            if isinstance(exc, BadModel):
                raise
            raise BadModel(f"{path}: model metadata is malformed ({type(exc).__name__}: {exc})") from None
        try:
            tensors = load(data)
        except Exception as exc:  # safetensors raises its own error type for corrupt data
            raise BadModel(f"{path}: truncated or corrupt tensor data ({exc})") from None
        try:
            net.load_state_dict(tensors, strict=True)
        except RuntimeError as exc:
            raise BadModel(f"{path}: weights do not match the model description ({exc})") from None
        for k, v in net.state_dict().items():
            if not torch.all(torch.isfinite(v)):
                raise BadModel(f"{path}: tensor {k!r} contains NaN or infinite values")
        try:
            return cls(
                net=net,
                space=str(m["space"]),
                indices=tuple(m["indices"]),
                normaliser=tuple(m["normaliser"]),
                feature=str(m.get("feature", "")),
                config=dict(m.get("config") or {}),
                seed=int(m.get("seed", 0)),
                provenance=dict(m.get("provenance") or {}, model_file=str(path)),
                heuristic=m.get("heuristic"),
                selection=m.get("selection"),
                history=[float(x) for x in m.get("history", [])],
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise BadModel(f"{path}: model metadata is malformed ({type(exc).__name__}: {exc})") from None


def _check_size(path: Path, input_dim: int, hidden: tuple[int, ...], file_bytes: int) -> None:
    """The declared network is within the limits and its float32 weights fit in the file."""
    if not 1 <= input_dim <= STATE_DIM or not 1 <= len(hidden) <= MAX_LAYERS \
            or any(not 1 <= h <= MAX_LAYER_SIZE for h in hidden):
        raise BadModel(f"{path}: declares input {input_dim} and hidden layers {list(hidden)[:MAX_LAYERS + 1]} "
                       f"(at most {STATE_DIM} inputs, {MAX_LAYERS} layers of {MAX_LAYER_SIZE} units)")
    dims = (input_dim, *hidden, 1)
    weights = sum(a * b + b for a, b in zip(dims[:-1], dims[1:]))
    if 4 * weights > file_bytes:
        raise BadModel(f"{path}: declares {weights} weights ({4 * weights} bytes) in a file of {file_bytes} bytes")
