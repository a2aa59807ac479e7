"""Deep Maximum Entropy IRL: the paper's end-to-end baseline (Sec. 6.1.1, App. C.4), in one module.

Reward network (cost convention, r = -c; see :mod:`ferl.reward.linear`)::

    h(s)   = Linear(128 -> 1)(ReLU(Linear(128 -> 128)(ReLU(Linear(27 -> 128)(x(s))))))
    c_w(s) = softplus(h(s))                                   (offline, Sec. 7)
    c_w(s) = softplus(Linear(1 + K -> 1)([h(s), phi_known(s)]))  (with K known features, Sec. 6)

with x(s) the 27-D Euclidean raw state (link xyz + object xyz, indices 70:97, unscaled as in the
reference) and Xavier-normal weights (gain of leaky ReLU, the reference's) and zero biases.

Training (App. C.4): 50 iterations. Each iteration plans D^w, one optimal trajectory per
demonstration start/goal pair under the current c_w (all pairs in one batched planner call,
|D^w| = |D*|); then it goes through the pairs in random order and takes one Adam step (lr 1e-3,
weight decay 1e-3) per pair on

    loss_j = (C_w(tau*_j) - C_w(tau^w_j)) / T,     C_w(tau) = sum_{s in tau} c_w(s),

the sample-based MaxEnt gradient of Eq. 8 for that pair (divided by T, as the reference averages
the cost over waypoints). :func:`deep_maxent_many` trains several independent runs in lockstep:
one planner call per iteration for all of them, their networks evaluated together by
:class:`StackedDeepCost` (a snapshot of the weights; the Adam steps stay one per run and pair).
"""

from __future__ import annotations

import contextlib
from dataclasses import asdict, dataclass, field
from typing import Any, Iterator, Sequence

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from ferl.planning import PlannerConfig
from ferl.reward.linear import InvalidReward, feature_values
from ferl.reward.maxent import (
    ProblemIndex,
    planner_calls,
    Progress,
    StackedMLP,
    WarmPlanner,
    demo_array,
    start_goal,
    trajectory_integral,
)
from ferl.state import STATE_DIM, subspace
from ferl.world.scene import DEFAULT_SCENE

INIT_GAIN = nn.init.calculate_gain("leaky_relu")


# ---------------------------------------------------------------------------------------------
# 1. Configuration


@dataclass(frozen=True)
class DeepMaxEntConfig:
    """Deep ME-IRL settings (App. C.4 defaults)."""

    hidden: tuple[int, ...] = (128, 128)
    """Hidden layers (ReLU)."""
    space: str = "27d"
    """Input subspace of the raw state (``ferl.state.SUBSPACES``)."""
    iterations: int = 50
    lr: float = 1e-3
    weight_decay: float = 1e-3
    counts: str = "states"
    """How C_w sums over a trajectory (as :class:`ferl.reward.maxent.MaxEntConfig`)."""
    planner: PlannerConfig = field(default_factory=PlannerConfig)
    warm_iterations: int = 15
    """Planner iterations of every iteration after the first, warm-started from the previous
    iteration's plans (:class:`ferl.reward.maxent.WarmPlanner`); 0: every iteration plans cold."""
    bucket_runs: bool = True
    """Plan with the runs' networks in buckets of similar numbers of problems (runs of N = 2 .. 10 differ
    five-fold; :meth:`ferl.reward.maxent.StackedMLP.bucket_models`); False: every run padded to the
    largest (the same costs up to float rounding, up to ~1.7x the network work)."""
    lockstep_updates: bool = True
    """Take the Adam steps of all runs together (:class:`LockstepAdam`: run i's j-th pair step with
    every other run's j-th, on stacked weights; the same update rule per run, equal up to float
    rounding); False: one run and one pair at a time (``torch.optim.Adam`` per run)."""

    def __post_init__(self) -> None:
        if not isinstance(self.warm_iterations, int) or self.warm_iterations < 0:
            raise InvalidReward(f"DeepMaxEntConfig.warm_iterations: expected a non-negative integer, got {self.warm_iterations!r}")
        if not self.hidden or not all(isinstance(h, int) and h > 0 for h in self.hidden):
            raise InvalidReward(f"DeepMaxEntConfig.hidden: expected positive layer sizes, got {self.hidden!r}")
        subspace(self.space)
        if not isinstance(self.iterations, int) or self.iterations < 0:
            raise InvalidReward(f"DeepMaxEntConfig.iterations: expected a non-negative integer, got {self.iterations!r}")
        for name in ("lr", "weight_decay"):
            v = getattr(self, name)
            if not np.isfinite(v) or v < 0 or (name == "lr" and v == 0):
                raise InvalidReward(f"DeepMaxEntConfig.{name}: expected a {'positive' if name == 'lr' else 'non-negative'} number, got {v!r}")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


# ---------------------------------------------------------------------------------------------
# 2. The reward network


class RewardNet(nn.Module):
    """c_w(s) >= 0 from the raw-state subspace (and optional known feature values)."""

    def __init__(self, input_dim: int, hidden: Sequence[int] = (128, 128), n_known: int = 0) -> None:
        super().__init__()
        dims = (input_dim,) + tuple(hidden) + (1,)
        self.layers = nn.ModuleList(nn.Linear(a, b) for a, b in zip(dims[:-1], dims[1:]))
        self.n_known = n_known
        self.combine = nn.Linear(1 + n_known, 1) if n_known else None
        self.input_dim, self.hidden = input_dim, tuple(hidden)

    def init_weights(self, seed: int) -> "RewardNet":
        g = torch.Generator().manual_seed(int(seed))
        with torch.no_grad():
            for layer in list(self.layers) + ([self.combine] if self.combine is not None else []):
                nn.init.xavier_normal_(layer.weight, gain=INIT_GAIN, generator=g)
                nn.init.zeros_(layer.bias)
        return self

    def forward(self, x: torch.Tensor, known: torch.Tensor | None = None) -> torch.Tensor:
        """(..., input_dim), known (..., K) -> (...) state costs."""
        for layer in self.layers[:-1]:
            x = F.relu(layer(x))
        h = self.layers[-1](x)
        if self.combine is not None:
            if known is None:
                raise InvalidReward(f"RewardNet: expected values of {self.n_known} known features")
            h = self.combine(torch.cat([h, known.to(h.dtype)], dim=-1))
        return F.softplus(h).squeeze(-1)


@dataclass(eq=False)
class DeepReward:
    """A learned deep reward: r(s) = -c_w(s). ``state_cost`` plugs into the planner."""

    net: RewardNet
    space: str = "27d"
    known: tuple[Any, ...] = ()
    """Known features (objects with ``forward(states)``) fed to the last layer."""
    objects: np.ndarray = field(default_factory=lambda: DEFAULT_SCENE.objects)
    info: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.indices = torch.tensor(subspace(self.space).indices, dtype=torch.long)
        if len(self.indices) != self.net.input_dim:
            raise InvalidReward(f"DeepReward: subspace {self.space!r} has {len(self.indices)} inputs, the network {self.net.input_dim}")
        if len(self.known) != self.net.n_known:
            raise InvalidReward(f"DeepReward.known: expected {self.net.n_known} features, got {len(self.known)}")
        self.objects = np.asarray(self.objects, dtype=np.float64)

    def cost(self, states: torch.Tensor) -> torch.Tensor:
        """c_w(s): (..., 97) -> (...), differentiable in states and weights; dtype of ``states``."""
        if states.shape[-1] != STATE_DIM:
            raise InvalidReward(f"DeepReward.cost: expected states (..., {STATE_DIM}), got {tuple(states.shape)}")
        p = next(self.net.parameters())
        x = states.index_select(-1, self.indices).to(p.dtype)
        known = feature_values(self.known, states).to(p.dtype) if self.known else None
        return self.net(x, known).to(states.dtype)

    state_cost = cost

    def predict_cost(self, states: np.ndarray, batch: int = 65536) -> np.ndarray:
        """c_w(s) in numpy, no gradient: (n, 97) -> (n,)."""
        s = np.asarray(states, dtype=np.float64)
        with torch.no_grad():
            parts = [self.cost(torch.as_tensor(s[i:i + batch])).numpy() for i in range(0, len(s), batch)]
        return np.concatenate(parts) if parts else np.zeros(0)


@contextlib.contextmanager
def frozen(net: nn.Module) -> Iterator[None]:
    """Parameters without gradients (planning needs gradients with respect to the states only)."""
    flags = [p.requires_grad for p in net.parameters()]
    for p in net.parameters():
        p.requires_grad_(False)
    try:
        yield
    finally:
        for p, f in zip(net.parameters(), flags):
            p.requires_grad_(f)


class StackedDeepCost:
    """The state costs of many runs' reward networks in one evaluation (planning only).

    Problem i belongs to run ``group[i]``; trajectories are routed as in
    :class:`ferl.reward.maxent.SegmentedCost`. The weights are a snapshot (no gradients to them).
    Known features (the same for every run) are evaluated once per state and combined with each
    run's own last layer.
    """

    def __init__(self, rewards: Sequence[DeepReward], starts: Sequence[np.ndarray], goals: Sequence[np.ndarray],
                 buckets: bool = True):
        nets = [r.net for r in rewards]
        layers = [(torch.stack([n.layers[i].weight for n in nets]), torch.stack([n.layers[i].bias for n in nets]))
                  for i in range(len(nets[0].layers))]
        self.known = rewards[0].known
        self.mlp = StackedMLP(layers, F.relu, rewards[0].indices.tolist(), output=None if self.known else F.softplus,
                              buckets=buckets)
        if self.known:
            self.combine_w = torch.stack([n.combine.weight[0] for n in nets]).detach()  # (R, 1 + K)
            self.combine_b = torch.stack([n.combine.bias[0] for n in nets]).detach()  # (R,)
        self.group = np.concatenate([np.full(len(s), i) for i, s in enumerate(starts)])
        self.index = ProblemIndex(np.concatenate(starts), np.concatenate(goals))
        if np.any(self.group[self.index.first_of()] != self.group):
            raise InvalidReward("StackedDeepCost: two problems of different runs have the same start and goal")

    @staticmethod
    def possible(rewards: Sequence[DeepReward]) -> bool:
        first = rewards[0]
        return len(rewards) > 1 and all(r.net.n_known == first.net.n_known and r.net.hidden == first.net.hidden and
                                        r.space == first.space and len(r.known) == len(first.known) and
                                        all(a is b or a == b for a, b in zip(r.known, first.known)) for r in rewards)

    def __call__(self, states: torch.Tensor) -> torch.Tensor:
        lead, tail = states.shape[:-2], states.shape[-2:]
        flat = states.reshape((-1,) + tuple(tail))
        model = self.group[self.index.lookup(flat)]
        h = self.mlp(flat, model)  # (N, T)
        if self.known:
            m = torch.as_tensor(model)
            w, b = self.combine_w.index_select(0, m), self.combine_b.index_select(0, m)
            known = feature_values(self.known, flat).to(h.dtype)  # (N, T, K)
            h = F.softplus(w[:, None, 0] * h + (known * w[:, None, 1:]).sum(-1) + b[:, None])
        return h.to(states.dtype).reshape(tuple(lead) + (tail[0],))


# ---------------------------------------------------------------------------------------------
# 3. Training


@dataclass(frozen=True)
class DeepMaxEntProblem:
    """One run: demonstrations (n, T, 97), a seed, optional known features."""

    demos: np.ndarray
    seed: int = 0
    known: tuple[Any, ...] = ()
    name: str = "run"

    def __post_init__(self) -> None:
        object.__setattr__(self, "demos", demo_array(self.demos, f"{self.name}: demos"))
        object.__setattr__(self, "known", tuple(self.known))
        if not isinstance(self.seed, (int, np.integer)) or self.seed < 0:
            raise InvalidReward(f"{self.name}: seed: expected a non-negative integer, got {self.seed!r}")


@dataclass(frozen=True)
class DeepMaxEntResult:
    reward: DeepReward
    losses: np.ndarray
    """(K,) mean per-pair loss (C(tau*) - C(tau^w)) / T of each iteration (before its steps)."""


def new_reward(problem: DeepMaxEntProblem, config: DeepMaxEntConfig) -> DeepReward:
    net = RewardNet(subspace(config.space).dim, config.hidden, len(problem.known)).init_weights(problem.seed)
    return DeepReward(net, config.space, problem.known, problem.demos[0, 0, 91:97].copy())


def pair_loss(reward: DeepReward, demo: torch.Tensor, sample: torch.Tensor, counts: str) -> torch.Tensor:
    """(C_w(tau*) - C_w(tau^w)) / T for one start/goal pair (Eq. 8 for one pair, as a loss)."""
    both = torch.stack([demo, sample])  # (2, T, 97)
    c = trajectory_integral(both, reward.cost(both), counts)
    return (c[0] - c[1]) / both.shape[1]


def same_structure(rewards: Sequence[DeepReward]) -> bool:
    """Whether the rewards' networks can be stacked: one architecture, input space and known features."""
    first = rewards[0]
    return all(r.net.n_known == first.net.n_known and r.net.hidden == first.net.hidden and r.space == first.space
               and len(r.known) == len(first.known) and all(a is b or a == b for a, b in zip(r.known, first.known))
               for r in rewards)


class LockstepAdam:
    """The per-pair Adam steps of R runs' reward networks, taken together (``lockstep_updates``).

    Each run goes through its own pairs in its own random order, one ``torch.optim.Adam`` step
    (L2 weight decay) per pair, as in the one-run loop; here step j of every run that has a j-th
    pair is one batched forward/backward on stacked weights (R, ...) and one element-wise Adam
    update of those runs' rows (per-run step counts and bias corrections), so 1620 pair steps of
    90 runs cost about as many torch calls as 30 steps of one run. Runs never interact: a run's
    rows get only its own loss's gradient, and the rows of runs without a j-th pair stay as they are.
    """

    def __init__(self, rewards: Sequence[DeepReward], config: DeepMaxEntConfig) -> None:
        if not same_structure(rewards):
            raise InvalidReward("LockstepAdam: the runs' networks differ in structure")
        self.rewards = list(rewards)
        self.nets = [r.net for r in rewards]
        self.params = [torch.stack([p.detach() for p in ps]).clone().requires_grad_(True)
                       for ps in zip(*(n.parameters() for n in self.nets))]
        self.exp_avg = [torch.zeros_like(p) for p in self.params]
        self.exp_avg_sq = [torch.zeros_like(p) for p in self.params]
        self.steps = np.zeros(len(rewards), dtype=np.int64)
        self.lr, self.weight_decay = config.lr, config.weight_decay
        self.betas, self.eps = (0.9, 0.999), 1e-8  # torch.optim.Adam's defaults
        self.n_layers = len(self.nets[0].layers)
        self.known = rewards[0].known
        self.indices = rewards[0].indices

    def _costs(self, params: list[torch.Tensor], x: torch.Tensor, known: torch.Tensor | None) -> torch.Tensor:
        """c_w of inputs x (A, S, d) (known values (A, S, K)) under the A runs' ``params`` -> (A, S)."""
        h = x
        for i in range(self.n_layers):
            w, b = params[2 * i], params[2 * i + 1]
            h = torch.baddbmm(b[:, None, :], h, w.transpose(1, 2))
            if i < self.n_layers - 1:
                h = F.relu(h)
        if known is not None:
            cw, cb = params[-2][:, 0, :], params[-1]  # (A, 1 + K), (A, 1)
            h = h * cw[:, None, :1] + (known * cw[:, None, 1:]).sum(-1, keepdim=True) + cb[:, None, :]
        return F.softplus(h).squeeze(-1)

    def epoch(self, demos: Sequence[torch.Tensor], samples: Sequence[torch.Tensor], orders: Sequence[np.ndarray],
              counts: str) -> list[float]:
        """One step per pair of every run (run i: pairs ``orders[i]`` of demos[i], samples[i] (n_i, T, 97));
        returns each run's mean pair loss (before its steps)."""
        r = len(self.nets)
        lengths = np.array([len(o) for o in orders])
        width = int(lengths.max())
        dtype = self.params[0].dtype
        t = demos[0].shape[1]
        # inputs of every (run, step) pair, padded to the longest run: (R, width, 2, T, ...)
        x = torch.zeros((r, width, 2, t, len(self.indices)), dtype=dtype)
        kn = torch.zeros((r, width, 2, t, len(self.known)), dtype=dtype) if self.known else None
        qs = torch.zeros((r, width, 2, t, 7), dtype=demos[0].dtype) if counts == "path" else None
        for i, order in enumerate(orders):
            idx = torch.as_tensor(np.asarray(order, dtype=np.int64))
            both = torch.stack([demos[i].index_select(0, idx), samples[i].index_select(0, idx)], dim=1)
            x[i, :len(order)] = both.index_select(-1, self.indices).to(dtype)
            if kn is not None:
                kn[i, :len(order)] = feature_values(self.known, both).to(dtype)
            if qs is not None:
                qs[i, :len(order)] = both[..., 0:7]
        losses = np.zeros((r, width))
        b1, b2 = self.betas
        for j in range(width):
            act = np.flatnonzero(lengths > j)
            whole = len(act) == r
            sel = None if whole else torch.as_tensor(act)
            pick = (lambda v: v) if whole else (lambda v: v.index_select(0, sel))  # noqa: E731
            params = [pick(p) for p in self.params]
            xj = pick(x[:, j]).reshape(len(act), 2 * t, -1)
            kj = None if kn is None else pick(kn[:, j]).reshape(len(act), 2 * t, -1)
            c = self._costs(params, xj, kj).reshape(len(act), 2, t).to(demos[0].dtype)
            total = trajectory_integral(None if qs is None else pick(qs[:, j]), c, counts)  # (A, 2) C_w
            loss = (total[:, 0] - total[:, 1]) / t
            grads = torch.autograd.grad(loss.sum(), self.params)
            losses[act, j] = loss.detach().numpy()
            # Adam (torch.optim.Adam's update, L2 weight decay) on the rows of the runs in this step
            self.steps[act] += 1
            step = self.steps[act].astype(np.float64)
            per_run = lambda v: torch.as_tensor(v, dtype=dtype)  # noqa: E731  (A,) numbers as tensors
            step_size = self.lr / (1.0 - b1 ** step)
            bc2_sqrt = np.sqrt(1.0 - b2 ** step)
            with torch.no_grad():
                for p, g, m, v in zip(self.params, grads, self.exp_avg, self.exp_avg_sq):
                    view = (len(act),) + (1,) * (p.ndim - 1)
                    pa, ga = pick(p), pick(g)
                    if self.weight_decay:
                        ga = ga.add(pa, alpha=self.weight_decay)
                    ma = pick(m).lerp_(ga, 1 - b1)
                    va = pick(v).mul_(b2).addcmul_(ga, ga, value=1 - b2)
                    denom = (va.sqrt() / per_run(bc2_sqrt).reshape(view)).add_(self.eps)
                    pa = pa + (per_run(-step_size).reshape(view) * ma) / denom
                    if whole:  # m and v were updated in place
                        p.copy_(pa)
                    else:
                        p.index_copy_(0, sel, pa)
                        m.index_copy_(0, sel, ma)
                        v.index_copy_(0, sel, va)
        self.write_back()
        return [float(losses[i, :lengths[i]].mean()) for i in range(r)]

    def write_back(self) -> None:
        """Copy the stacked weights into each run's network."""
        with torch.no_grad():
            for i, net in enumerate(self.nets):
                for p, stacked in zip(net.parameters(), self.params):
                    p.copy_(stacked[i])


def deep_maxent_many(problems: Sequence[DeepMaxEntProblem], config: DeepMaxEntConfig = DeepMaxEntConfig(),
                     progress: Progress | None = None, label: str = "deep ME-IRL") -> list[DeepMaxEntResult]:
    """Deep ME-IRL for several independent runs in lockstep (one planner call per iteration for all)."""
    problems = list(problems)
    if not problems:
        raise InvalidReward("problems: expected at least one DeepMaxEntProblem")
    if not isinstance(config, DeepMaxEntConfig):
        raise InvalidReward(f"config: expected a DeepMaxEntConfig, got {type(config).__name__}")
    rewards = [new_reward(p, config) for p in problems]
    lockstep = LockstepAdam(rewards, config) if config.lockstep_updates and same_structure(rewards) else None
    optims = [] if lockstep is not None else \
        [torch.optim.Adam(r.net.parameters(), lr=config.lr, weight_decay=config.weight_decay) for r in rewards]
    rngs = [np.random.default_rng(p.seed) for p in problems]
    pairs = [start_goal(p.demos) for p in problems]
    demos = [torch.as_tensor(p.demos) for p in problems]
    losses: list[list[float]] = [[] for _ in problems]
    starts, goals, objs = [s for s, _, _ in pairs], [g for _, g, _ in pairs], [o for _, _, o in pairs]
    calls = planner_calls(starts, goals)  # runs sharing a start/goal pair need separate calls
    n_plans = sum(len(s) for s in starts)
    planner = WarmPlanner(config.planner, config.warm_iterations)
    for k in range(config.iterations):
        # D^w: the optimum under the current reward for every demonstration's start/goal pair
        samples: list[torch.Tensor] = [torch.empty(0)] * len(problems)
        for c, call in enumerate(calls):
            rs, st, gl, ob = ([x[i] for i in call] for x in (rewards, starts, goals, objs))
            if StackedDeepCost.possible(rs):
                with torch.no_grad():
                    stacked = StackedDeepCost(rs, st, gl, buckets=config.bucket_runs)
                result, sizes = planner(c, stacked, st, gl, ob)
            else:
                with contextlib.ExitStack() as stack:
                    for r in rs:
                        stack.enter_context(frozen(r.net))
                    result, sizes = planner(c, [r.cost for r in rs], st, gl, ob)
            offsets = np.concatenate([[0], np.cumsum(sizes)])
            for j, i in enumerate(call):
                samples[i] = torch.as_tensor(result.states[offsets[j]:offsets[j + 1]])
        # one Adam step per start/goal pair, pairs in random order
        if lockstep is not None:
            orders = [rng.permutation(len(mine)) for rng, mine in zip(rngs, samples)]
            for i, loss in enumerate(lockstep.epoch(demos, samples, orders, config.counts)):
                losses[i].append(loss)
        for i, (r, opt) in enumerate(zip(rewards, optims)):
            mine = samples[i]
            step_losses = []
            for j in rngs[i].permutation(len(mine)):
                loss = pair_loss(r, demos[i][j], mine[j], config.counts)
                opt.zero_grad(set_to_none=True)
                loss.backward()
                opt.step()
                step_losses.append(loss.item())
            losses[i].append(float(np.mean(step_losses)))
        if progress is not None:
            progress(f"{label}: iteration {k + 1}/{config.iterations}, {len(problems)} runs, {n_plans} plans, "
                     f"mean loss {np.mean([l[-1] for l in losses]):.4g}")
    out = []
    for p, r, l in zip(problems, rewards, losses):
        r.info = {"learner": "deep_maxent", "seed": int(p.seed), "name": p.name, "n_demos": int(len(p.demos)),
                  "config": config.to_dict()}
        r.net.eval()
        out.append(DeepMaxEntResult(r, np.asarray(l)))
    return out


def deep_maxent(demos: Any, config: DeepMaxEntConfig = DeepMaxEntConfig(), seed: int = 0,
                known: Sequence[Any] = (), progress: Progress | None = None) -> DeepMaxEntResult:
    """Deep ME-IRL from demonstrations (list of Trajectory or (n, T, 97))."""
    return deep_maxent_many([DeepMaxEntProblem(demo_array(demos), seed, tuple(known))], config, progress)[0]
