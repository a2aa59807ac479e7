"""Shallow ME-IRL baseline (App. D.2): a linear reward over K frozen random networks.

Each random feature is a randomly initialised, never trained network of the feature-network
architecture with 2 x 256 hidden units (leaky ReLU, softplus output, the reference's Xavier
initialisation) on the 27-D Euclidean raw state, normalised like a learned feature: by its min /
max over the training states (here the demonstrations' states), so it lies in [0, 1] there. The
weights over them are learned by the same sample-based MaxEnt IRL as offline FERL
(:mod:`ferl.reward.maxent`, Eq. 8-9); the paper uses K = 1, 2, 3, 5, 10.
"""

from __future__ import annotations

import numpy as np
import torch

from ferl.features.learned import LearnedFeature
from ferl.features.network import make_net
from ferl.reward.linear import InvalidReward
from ferl.reward.maxent import MaxEntProblem, demo_array
from ferl.state import subspace

N_RANDOM = (1, 2, 3, 5, 10)
HIDDEN = (256, 256)


def random_features(k: int, seed: int, states: np.ndarray, space: str = "27d",
                    hidden: tuple[int, ...] = HIDDEN) -> tuple[LearnedFeature, ...]:
    """``k`` frozen random features, normalised to [0, 1] on ``states`` (n, 97)."""
    if not isinstance(k, (int, np.integer)) or k < 1:
        raise InvalidReward(f"k: expected a positive number of random features, got {k!r}")
    sub = subspace(space)
    s = torch.as_tensor(np.asarray(states, dtype=np.float64).reshape(-1, 97))
    out = []
    ss = np.random.SeedSequence([int(seed), int(k)])
    for i, child in enumerate(ss.spawn(k)):
        net = make_net(sub.dim, hidden, int(child.generate_state(1)[0]))
        f = LearnedFeature(net, space, sub.indices, (0.0, 1.0), feature=f"random_{i}", seed=int(seed),
                           provenance={"kind": "random", "k": int(k), "index": i})
        with torch.no_grad():
            v = f.raw(s)
        f.normaliser = (float(v.min()), float(max(v.max(), v.min() + 1e-12)))
        out.append(f)
    return tuple(out)


def shallow_problem(demos, k: int, seed: int, name: str = "shallow") -> MaxEntProblem:
    """A MaxEnt problem over ``k`` random features normalised on the demonstrations' states."""
    d = demo_array(demos)
    return MaxEntProblem(random_features(k, seed, d), d, seed, name)
