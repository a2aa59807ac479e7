"""Input spaces beyond the paper's index subspaces: object-relative coordinates.

The paper feeds the network a selection of raw-state entries (``ferl.state.SUBSPACES``: 36d, 27d,
9d, 6d-laptop, ...). Features about objects are functions of where the EE is *relative to* an
object, which a network on absolute coordinates must discover from few traces, and which it
cannot extrapolate to object positions it never saw (App. B.3, *test laptop location*). The
spaces here give it relative coordinates directly, generically (relative vectors and horizontal
distances between the EE and the objects; no feature formula, e.g. no distance to the segment
between the objects):

| name | dim | content |
|---|---|---|
| ``rel-laptop`` | 4 | EE - laptop (xyz), horizontal distance EE-laptop |
| ``rel-human`` | 4 | EE - human (xyz), horizontal distance EE-human |
| ``rel-objects`` | 11 | EE - a, EE - b, b - a (xyz), horizontal distances EE-a, EE-b |
| ``ee-rel`` | 23 | EE rotation (9), EE xyz (3), ``rel-objects`` (11) |
| ``36d+rel`` | 47 | the paper's 36d, ``rel-objects`` (11) |

(Slot a holds the human or object 1, slot b the laptop or object 2.) Every space maps raw states
(..., 97) to (..., dim) and works on numpy arrays and torch tensors alike (differentiable).

:func:`input_space` resolves these and the paper's subspaces by name. ``ferl.features`` stores a
learned feature's input as raw-state *indices*, which cannot express a transformed space; until it
has a hook for that, :func:`learn_in_space` trains the very same network and loss
(``ferl.features.training``'s trainer, on transformed inputs) and returns a :class:`SpaceFeature`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from ferl.state import EE_POSITION, EE_ROTATION, OBJECT_A, OBJECT_B, STATE_DIM, SUBSPACES

Array = Any  # numpy.ndarray or torch.Tensor


def _is_torch(x: Array) -> bool:
    return type(x).__module__.startswith("torch")


def _cat(parts: list[Array]) -> Array:
    if _is_torch(parts[0]):
        import torch

        return torch.cat(parts, dim=-1)
    return np.concatenate(parts, axis=-1)


def _hdist(v: Array) -> Array:
    """Horizontal (xy) length of vectors (..., 3) -> (..., 1)."""
    sq = v[..., 0:1] ** 2 + v[..., 1:2] ** 2
    if _is_torch(v):
        import torch

        return torch.sqrt(sq + 1e-12)
    return np.sqrt(sq)


def _check(states: Array) -> None:
    if states.shape[-1] != STATE_DIM:
        raise ValueError(f"states: expected last dimension {STATE_DIM}, got shape {tuple(states.shape)}")


def rel_laptop(states: Array) -> Array:
    """EE - laptop (xyz) and their horizontal distance: (..., 4)."""
    d = states[..., EE_POSITION] - states[..., OBJECT_B]
    return _cat([d, _hdist(d)])


def rel_human(states: Array) -> Array:
    """EE - human (xyz) and their horizontal distance: (..., 4)."""
    d = states[..., EE_POSITION] - states[..., OBJECT_A]
    return _cat([d, _hdist(d)])


def rel_objects(states: Array) -> Array:
    """EE - a, EE - b, b - a (xyz) and the horizontal distances EE-a, EE-b: (..., 11)."""
    ee, a, b = states[..., EE_POSITION], states[..., OBJECT_A], states[..., OBJECT_B]
    da, db = ee - a, ee - b
    return _cat([da, db, b - a, _hdist(da), _hdist(db)])


def ee_rel(states: Array) -> Array:
    """EE rotation (9), EE xyz (3) and :func:`rel_objects` (11): (..., 23)."""
    return _cat([states[..., EE_ROTATION], states[..., EE_POSITION], rel_objects(states)])


def paper36_rel(states: Array) -> Array:
    """The paper's 36d (EE rotation, link xyz, object xyz) and :func:`rel_objects`: (..., 47)."""
    return _cat([states[..., 61:97], rel_objects(states)])


@dataclass(frozen=True)
class InputSpace:
    """A named map from raw states (..., 97) to network inputs (..., dim), numpy or torch."""

    name: str
    dim: int
    description: str
    fn: Callable[[Array], Array] = field(repr=False)
    indices: tuple[int, ...] | None = None
    """Raw-state indices when the space is a plain selection (the paper's subspaces), else None."""

    def __call__(self, states: Array) -> Array:
        _check(states)
        return self.fn(states)


def _selection(name: str) -> InputSpace:
    sub = SUBSPACES[name]
    idx = list(sub.indices)

    def select(states: Array) -> Array:
        return states[..., idx]

    return InputSpace(name, sub.dim, sub.description, select, tuple(sub.indices))


RELATIVE_SPACES: dict[str, InputSpace] = {
    s.name: s
    for s in (
        InputSpace("rel-laptop", 4, "EE - laptop (xyz) + horizontal distance", rel_laptop),
        InputSpace("rel-human", 4, "EE - human (xyz) + horizontal distance", rel_human),
        InputSpace("rel-objects", 11, "EE - a, EE - b, b - a (xyz) + horizontal distances to a and b", rel_objects),
        InputSpace("ee-rel", 23, "EE rotation (9) + EE xyz (3) + rel-objects (11)", ee_rel),
        InputSpace("36d+rel", 47, "the paper's 36d + rel-objects (11)", paper36_rel),
    )
}
"""The object-relative spaces of this module."""


def space_names() -> tuple[str, ...]:
    """Every name :func:`input_space` resolves: the paper's subspaces, then the relative spaces."""
    return tuple(SUBSPACES) + tuple(RELATIVE_SPACES)


def input_space(name: str) -> InputSpace:
    """The input space called ``name`` (a ``ferl.state.SUBSPACES`` subspace or a relative space)."""
    if name in RELATIVE_SPACES:
        return RELATIVE_SPACES[name]
    if name in SUBSPACES:
        return _selection(name)
    raise KeyError(f"unknown input space {name!r}; known: {list(space_names())}")


# ---------------------------------------------------------------------------------------------
# Learning on a transformed space (thin wrapper around ferl.features.training's trainer)
# ---------------------------------------------------------------------------------------------


@dataclass(eq=False)
class SpaceFeature:
    """A feature network on an :class:`InputSpace`, normalised by its min / max on the training states."""

    net: Any
    """``ferl.features.network.FeatureNet`` on the space's inputs."""
    space: str
    normaliser: tuple[float, float]
    feature: str = ""
    seed: int = 0
    history: list[float] = field(default_factory=list)

    def forward(self, states: Any) -> Any:
        """(..., 97) tensor -> (...) normalised values (differentiable)."""
        lo, hi = self.normaliser
        p = next(self.net.parameters())
        y = self.net(input_space(self.space)(states).to(p.dtype))
        return (y - lo) / max(hi - lo, 1e-12)

    def predict(self, states: np.ndarray) -> np.ndarray:
        """(n, 97) numpy -> (n,) float64 normalised values."""
        import torch

        a = np.asarray(states, dtype=np.float64)
        with torch.no_grad():
            x = torch.from_numpy(np.ascontiguousarray(input_space(self.space)(a), dtype=np.float32))
            y = self.net(x).double().numpy()
        lo, hi = self.normaliser
        return (y - lo) / max(hi - lo, 1e-12)


def learn_in_space(traces: list, feature: str, space: str, config: Any = None, seed: int = 0,
                   epochs: int | None = None) -> SpaceFeature:
    """Learn ``feature`` from ``traces`` with the network on input space ``space`` (any name of
    :func:`space_names`): the same tuples, loss, optimiser and normalisation as
    :func:`ferl.features.training.learn_feature`, with the inputs transformed first.

    Uses that module's trainer (``_Run``) and seed derivation, so for a plain subspace it trains
    the same network as ``learn_feature(traces, feature, config, seed, space)``.
    """
    from ferl.features.network import make_net
    from ferl.features.pairs import TupleDataset
    from ferl.features.training import _INIT, _SHUFFLE, TrainConfig, _Run, check_traces, derive_seed, flush_denormals, one_torch_thread

    config = TrainConfig() if config is None else config
    sp = input_space(space)
    traces = check_traces(traces, feature)
    data = TupleDataset.from_traces(traces, config.equiv_repeat)
    X = np.asarray(sp(data.states), dtype=np.float64)
    net = make_net(sp.dim, config.hidden, derive_seed(seed, _INIT), standardise=config.standardise_inputs)
    if config.standardise_inputs:  # as ferl.features.training.new_run
        import torch

        mean, std = X.mean(0), X.std(0)
        net.set_standardisation(torch.from_numpy(mean).float(), torch.from_numpy(std).float())
        X = (X - mean) / net.input_std.double().numpy()
    run = _Run(net, X, config, np.random.default_rng(derive_seed(seed, _SHUFFLE)))
    n_epochs = config.epochs if epochs is None else epochs
    with flush_denormals(), one_torch_thread():
        run.train(data, n_epochs, "train", space, None)
        lo, hi = run.normaliser()
    return SpaceFeature(run.sync(), space, (lo, hi), feature, int(seed), list(run.history))


def random_space_predictions(space: str, states: np.ndarray, hidden: tuple[int, ...] = (64, 64), n: int = 10,
                             seed: int = 12345) -> np.ndarray:
    """(n, len(states)) outputs of ``n`` untrained networks on ``space`` (the MSE_norm baseline)."""
    import torch

    from ferl.features.network import make_net

    sp = input_space(space)
    x = torch.from_numpy(np.ascontiguousarray(sp(np.asarray(states, dtype=np.float64)), dtype=np.float32))
    with torch.no_grad():
        return np.stack([make_net(sp.dim, tuple(hidden), seed + r)(x).double().numpy() for r in range(n)])
