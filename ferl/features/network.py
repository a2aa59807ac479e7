"""The feature network phi_psi: R^d -> R+ (App. C.1).

``d`` (the input subspace) -> hidden layers (default 2 x 64) with leaky ReLU (slope 0.01) ->
one unit with softplus. Weights Xavier-normal with gain ``calculate_gain('leaky_relu')`` =
sqrt(2 / (1 + 0.01^2)) ~= sqrt(2), biases zero: the reference's initialisation.

Input standardisation (``(x - mean) / std`` with the training states' statistics, fixed
buffers) is optional and off by default: the paper feeds raw coordinates.
"""

from __future__ import annotations

from typing import Sequence

import torch
import torch.nn.functional as F
from torch import nn

LEAKY_SLOPE = 0.01
INIT_GAIN = nn.init.calculate_gain("leaky_relu")  # the reference's gain, ~sqrt(2)


class FeatureNet(nn.Module):
    """MLP ``input_dim -> hidden... -> 1`` (leaky ReLU, softplus output), float32."""

    def __init__(self, input_dim: int, hidden: Sequence[int] = (64, 64), standardise: bool = False) -> None:
        super().__init__()
        if not isinstance(input_dim, int) or input_dim < 1:
            raise ValueError(f"input_dim: expected a positive integer, got {input_dim!r}")
        hidden = tuple(hidden)
        if not hidden or not all(isinstance(h, int) and h >= 1 for h in hidden):
            raise ValueError(f"hidden: expected one or more positive layer sizes, got {hidden!r}")
        self.input_dim = input_dim
        self.hidden = hidden
        self.standardise = bool(standardise)
        dims = (input_dim,) + hidden + (1,)
        # skip_init: no draw from (and no change to) torch's global RNG; zeros until init_weights/load
        self.layers = nn.ModuleList(nn.utils.skip_init(nn.Linear, a, b) for a, b in zip(dims[:-1], dims[1:]))
        with torch.no_grad():
            for p in self.parameters():
                p.zero_()
        if self.standardise:
            self.register_buffer("input_mean", torch.zeros(input_dim))
            self.register_buffer("input_std", torch.ones(input_dim))

    def init_weights(self, generator: torch.Generator) -> "FeatureNet":
        """Xavier-normal weights (gain ~sqrt(2)) and zero biases, drawn from ``generator`` only."""
        with torch.no_grad():
            for layer in self.layers:
                nn.init.xavier_normal_(layer.weight, gain=INIT_GAIN, generator=generator)
                nn.init.zeros_(layer.bias)
        return self

    def set_standardisation(self, mean: torch.Tensor, std: torch.Tensor) -> None:
        if not self.standardise:
            raise ValueError("set_standardisation: this FeatureNet was built with standardise=False")
        with torch.no_grad():
            self.input_mean.copy_(torch.as_tensor(mean, dtype=self.input_mean.dtype))
            self.input_std.copy_(torch.as_tensor(std, dtype=self.input_std.dtype).clamp(min=1e-6))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(..., input_dim) -> (...) un-normalised feature values (> 0)."""
        if self.standardise:
            x = (x - self.input_mean) / self.input_std
        return self.forward_standardised(x)

    def forward_standardised(self, x: torch.Tensor) -> torch.Tensor:
        """The network on inputs already standardised (what the trainers train on)."""
        for layer in self.layers[:-1]:
            x = F.leaky_relu(layer(x), LEAKY_SLOPE)
        return F.softplus(self.layers[-1](x)).squeeze(-1)


def make_net(input_dim: int, hidden: Sequence[int], seed_or_generator: int | torch.Generator,
             standardise: bool = False) -> FeatureNet:
    """A freshly initialised :class:`FeatureNet`; global torch RNG state is not touched."""
    g = seed_or_generator
    if not isinstance(g, torch.Generator):
        g = torch.Generator().manual_seed(int(g))
    return FeatureNet(input_dim, hidden, standardise).init_weights(g)
