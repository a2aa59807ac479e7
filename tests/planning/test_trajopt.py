"""The trajectory optimiser (ferl.planning): the project's replacement for TrajOpt.

Budget: about 20 s on a 2-core machine (small batches, short runs).
"""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest
import torch

from ferl.features.ground_truth import laptop, table
from ferl.planning import (
    GroundTruthCost,
    PlannerConfig,
    PlannerInputError,
    parse_gt_spec,
    plan,
    random_shooting,
    straight_line,
    trajectory_cost,
    upsample,
)
from ferl.planning.trajopt import cost_terms, efficiency_cost
from ferl.robot.fk import fk
from ferl.robot.jaco import LIMITED, LOWER, UPPER, within_limits
from ferl.state import EE_POSITION, make_states as make_states_np
from ferl.state_torch import make_states_torch as make_states
from ferl.world.sampling import sample_within_limits
from ferl.world.scene import DEFAULT_SCENE, TABLE_Z

OBJECTS = DEFAULT_SCENE.objects
TABLE_LAPTOP = parse_gt_spec("gt:table=1,laptop=1")
QUICK = PlannerConfig(iterations=30, n_inits=2)


def problems(n: int, seed: int = 0, min_ee_distance: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """n start/goal pairs within the joint limits, every link origin 5 cm above the planner's table
    limit, end effectors at least ``min_ee_distance`` apart (as the paper's random pairs)."""
    rng = np.random.default_rng(seed)
    q = sample_within_limits(4000, rng)
    _, pos = fk(q)
    q = q[np.all(pos[..., 2] > PlannerConfig().z_min + 0.05, axis=-1)]
    ee = fk(q)[1][:, -1]
    starts, goals = [], []
    i = 0
    while len(starts) < n:
        a, b = q[2 * i], q[2 * i + 1]
        if np.linalg.norm(ee[2 * i] - ee[2 * i + 1]) > min_ee_distance:
            starts.append(a)
            goals.append(b)
        i += 1
    return np.array(starts), np.array(goals)


@pytest.fixture(scope="module")
def four():
    return problems(4, seed=1)


@pytest.fixture(scope="module")
def planned(four):
    start, goal = four
    return plan(start, goal, TABLE_LAPTOP, OBJECTS, QUICK)


# --- the objective ---------------------------------------------------------------------------


def test_torch_states_equal_the_numpy_states():
    q = np.random.default_rng(0).uniform(-7, 7, size=(3, 5, 7))
    st = make_states(torch.tensor(q), torch.tensor(OBJECTS))
    assert st.shape == (3, 5, 97)
    np.testing.assert_allclose(st.numpy(), make_states_np(q, OBJECTS), atol=1e-12)


def test_torch_states_gradient_matches_finite_differences():
    q = torch.tensor(np.random.default_rng(1).uniform(-4, 4, size=(1, 2, 7)), requires_grad=True)
    objects = torch.tensor(OBJECTS, requires_grad=True)
    assert torch.autograd.gradcheck(make_states, (q, objects))


@pytest.mark.parametrize("mode", ["constraint", "barrier"])
def test_trajectory_cost_gradient_matches_finite_differences(mode):
    cost = GroundTruthCost.from_weights({"table": 1.0, "laptop": 2.0, "coffee": 0.5, "human": 1.0})
    config = PlannerConfig(table=mode, table_margin=0.3)  # a high table: some states violate it
    start, goal = problems(2, seed=3)
    q0 = upsample(straight_line(start, goal), 9) + np.random.default_rng(2).normal(0, 0.2, (2, 9, 7))
    q = torch.tensor(q0, requires_grad=True)
    z = make_states_np(q0, OBJECTS)[..., 72:91:3]
    assert (z < config.z_min).any(), "the table term must be active for this check to mean something"
    assert torch.autograd.gradcheck(lambda x: trajectory_cost(x, cost, OBJECTS, config), (q,))


def test_efficiency_is_trajopts_joint_velocity_cost_at_any_upsampling():
    interior = np.array([0, 1, 1, 1, 0])[None, :, None]
    w = straight_line(*problems(2, seed=4)) + np.random.default_rng(0).normal(0, 0.3, (2, 5, 7)) * interior
    on_waypoints = 0.22 * ((np.diff(w, axis=1)) ** 2).sum((1, 2))
    for n in (5, 41, 81):
        got = efficiency_cost(torch.tensor(upsample(w, n)), PlannerConfig()).numpy()
        np.testing.assert_allclose(got, on_waypoints, rtol=1e-12)


def test_feature_cost_is_a_line_integral_weighted_by_joint_space_length():
    start, goal = problems(1, seed=5)
    q = torch.tensor(upsample(straight_line(start, goal), 41))
    states = make_states(q, torch.tensor(OBJECTS))
    constant = cost_terms(q, states, lambda s: torch.ones(s.shape[:-1], dtype=s.dtype), PlannerConfig())
    assert constant["features"].item() == pytest.approx(np.linalg.norm(goal - start), rel=1e-9)


def test_upsample_is_linear_and_keeps_the_waypoints():
    w = np.random.default_rng(0).normal(size=(3, 5, 7))
    up = upsample(w, 41)
    assert up.shape == (3, 41, 7)
    np.testing.assert_allclose(up[:, ::10], w, atol=1e-12)
    np.testing.assert_allclose(up[:, 5], 0.5 * (w[:, 0] + w[:, 1]), atol=1e-12)
    wt = torch.tensor(w, requires_grad=True)
    upt = upsample(wt, 41)
    np.testing.assert_allclose(upt.detach().numpy(), up, atol=1e-12)
    upt.sum().backward()
    assert wt.grad is not None


# --- the optimiser ---------------------------------------------------------------------------


def test_history_is_non_increasing_and_ends_at_the_returned_cost(planned):
    h = planned.history
    assert h.shape == (4, QUICK.iterations)
    assert np.all(np.diff(h, axis=1) <= 1e-12)
    assert np.all(h[:, 0] <= planned.initial_cost + 1e-12)
    # the history is in the optimisation's precision (float32 by default), the cost in float64
    np.testing.assert_allclose(planned.cost, h[:, -1], rtol=1e-5)
    assert np.all(planned.cost < planned.initial_cost), "the optimiser improved nothing"


def test_plan_shapes_and_consistency(planned, four):
    start, goal = four
    assert planned.q.shape == (4, 41, 7) and planned.states.shape == (4, 41, 97)
    assert planned.waypoints.shape == (4, 5, 7) and planned.times[-1] == 20.0
    np.testing.assert_allclose(planned.q[:, 0], start, atol=1e-12)
    np.testing.assert_allclose(planned.q[:, -1], goal, atol=1e-12)
    np.testing.assert_allclose(planned.q, upsample(planned.waypoints, 41), atol=1e-12)
    np.testing.assert_allclose(planned.states, make_states_np(planned.q, OBJECTS), atol=1e-12)
    again = trajectory_cost(torch.tensor(planned.q), TABLE_LAPTOP, OBJECTS, QUICK).numpy()
    np.testing.assert_allclose(planned.cost, again, rtol=1e-9)


def test_joint_limits_are_respected():
    """Start and goal at the limits of joints 2, 4, 6 with a cost pulling beyond them."""
    start, goal = problems(3, seed=6)
    start[:, LIMITED] = LOWER[LIMITED] + 0.01
    goal[:, LIMITED] = UPPER[LIMITED] - 0.01
    beyond = lambda s: -10.0 * (s[..., 1] + s[..., 3] + s[..., 5])  # noqa: E731  wants q2, q4, q6 large
    result = plan(start, goal, beyond, OBJECTS, PlannerConfig(iterations=20, n_inits=2, table="none"))
    assert within_limits(result.q).all()
    assert np.isclose(result.waypoints[:, 1:-1][..., LIMITED], UPPER[LIMITED], atol=1e-9).any()


def test_table_is_respected():
    """The table feature pulls the arm down; no link origin goes below the table limit."""
    start, goal = problems(3, seed=7)
    config = PlannerConfig(iterations=40, n_inits=2)
    result = plan(start, goal, parse_gt_spec("gt:table=5"), OBJECTS, config)
    z = result.states[:, 1:-1, 72:91:3]
    assert result.feasible.all()
    assert z.min() >= config.z_min - config.feasibility_tol
    assert z.min() < config.z_min + 0.02, "the table limit was never approached: the check means nothing"
    assert (result.states[..., 88:91][..., 2] > TABLE_Z).all()


@pytest.mark.parametrize("spec", ["gt:table=1,laptop=1", "gt:laptop=2,coffee=1", "gt:proxemics=1,table=0.5"])
def test_beats_straight_line_and_random_shooting(spec):
    start, goal = problems(5, seed=8)
    cost = parse_gt_spec(spec)
    config = PlannerConfig(iterations=40, n_inits=2)
    result = plan(start, goal, cost, OBJECTS, config)
    line = trajectory_cost(torch.tensor(upsample(straight_line(start, goal), 41)), cost, OBJECTS, config).numpy()
    shooting = random_shooting(start, goal, cost, OBJECTS, config, n_samples=128, seed=0)
    assert np.all(result.cost <= line + 1e-9)
    assert np.all(result.cost <= shooting.cost + 1e-9)
    assert result.cost.sum() < 0.95 * line.sum()


@pytest.mark.parametrize("dtype", ["float64", "float32"])
@pytest.mark.slow
def test_batched_equals_unbatched(four, dtype):
    """A problem's plan does not depend on the batch it is planned in, to the bit, in float32 too.

    The planner mixes no problems and computes every problem element-wise (gathered upsampling,
    FK, costs, L-BFGS); only a state cost built on matmuls (a network's GEMM rounds a row
    differently with the batch's shape) brings the BLAS's rounding in. Before the upsampling was a
    gather, its GEMM backward did: float32 plans then differed by up to 0.03 rad in a waypoint.
    """
    start, goal = four
    objects = np.stack([OBJECTS, OBJECTS + [0, 0, 0, 0.2, 0.1, 0], OBJECTS, OBJECTS + [0, 0, 0, 0.1, -0.2, 0]])
    config = PlannerConfig(iterations=30, n_inits=2, dtype=dtype)
    batched = plan(start, goal, TABLE_LAPTOP, objects, config)
    for i in range(len(start)):
        alone = plan(start[i], goal[i], TABLE_LAPTOP, objects[i], config)
        np.testing.assert_array_equal(alone.cost, batched.cost[i : i + 1])
        np.testing.assert_array_equal(alone.waypoints[0], batched.waypoints[i])


def test_a_network_cost_keeps_plans_batch_invariant_to_its_blas_rounding(four):
    """With a network as the state cost, float32 plans of one problem in different batches agree in
    cost up to the GEMM's rounding as L-BFGS amplifies it. Measured on 16 problems under 4 kernel
    settings: within 3e-8 relative; 1-ulp gradient differences have given up to 6e-4 (the GEMM
    upsampling of an earlier version); held to 10x that."""
    start, goal = four
    torch.manual_seed(0)
    net = torch.nn.Sequential(torch.nn.Linear(3, 32), torch.nn.Tanh(), torch.nn.Linear(32, 1)).requires_grad_(False)

    def cost(states):
        return torch.nn.functional.softplus(net(states[..., EE_POSITION].float()).squeeze(-1)).to(states.dtype)

    config = PlannerConfig(iterations=30, n_inits=2)
    batched = plan(start, goal, cost, OBJECTS, config)
    for i in range(len(start)):
        alone = plan(start[i], goal[i], cost, OBJECTS, config)
        np.testing.assert_allclose(alone.cost, batched.cost[i : i + 1], rtol=6e-3)


@pytest.mark.slow
def test_same_seed_same_plan_and_float32_matches_float64(four):
    start, goal = four
    a = plan(start, goal, TABLE_LAPTOP, OBJECTS, QUICK)
    b = plan(start, goal, TABLE_LAPTOP, OBJECTS, QUICK)
    np.testing.assert_array_equal(a.q, b.q)
    f64 = plan(start, goal, TABLE_LAPTOP, OBJECTS, PlannerConfig(iterations=30, n_inits=2, dtype="float64"))
    assert a.q.dtype == np.float64 and a.cost.dtype == np.float64
    np.testing.assert_allclose(a.cost, f64.cost, rtol=0.02)


def test_state_cost_sees_whole_trajectories_from_the_exact_start_to_the_exact_goal(four):
    """The contract ferl.reward relies on to tell problems apart inside one planner call."""
    start, goal = four
    seen = []

    def spy(states):
        ends = states[..., [0, -1], 0:7].detach().double().numpy()
        seen.append(ends.reshape(-1, 2, 7))
        return TABLE_LAPTOP(states)

    for dtype in ("float32", "float64"):
        seen.clear()
        plan(start, goal, spy, OBJECTS, PlannerConfig(iterations=5, n_inits=2, dtype=dtype))
        ends = np.concatenate(seen)
        keys = {tuple(np.r_[s, g].astype(dtype)) for s, g in zip(start, goal)}
        assert all(tuple(e.reshape(-1).astype(dtype)) in keys for e in ends)


@pytest.mark.slow
def test_goal_position_as_a_soft_constraint():
    start, goal = problems(2, seed=9)
    target = fk(goal)[1][:, -1] + [0.05, -0.05, 0.03]
    result = plan(start, goal, TABLE_LAPTOP, OBJECTS, PlannerConfig(iterations=60, n_inits=1), goal_xyz=target)
    reached = result.states[:, -1, 88:91]
    assert np.linalg.norm(reached - target, axis=1).max() < 0.02
    np.testing.assert_allclose(result.q[:, 0], start, atol=1e-12)


def test_random_shooting_history_and_limits():
    start, goal = problems(2, seed=10)
    rs = random_shooting(start, goal, TABLE_LAPTOP, OBJECTS, n_samples=16, seed=3, std=1.0)
    assert rs.history.shape == (2, 16) and np.all(np.diff(rs.history, axis=1) <= 0)
    assert within_limits(rs.q).all()
    np.testing.assert_allclose(rs.cost, rs.history[:, -1], rtol=1e-5)


# --- bad input -------------------------------------------------------------------------------

GOOD = problems(1, seed=11)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(start=np.zeros(6)), "start: expected shape"),
        (dict(goal=np.zeros((2, 3, 7))), "goal: expected shape"),
        (dict(start=np.full(7, np.nan)), "start: non-finite"),
        (dict(goal=np.r_[GOOD[1][0][:5], np.inf, 0.0]), "goal: non-finite joint angle at problem 0, joint 6"),
        (dict(start=np.r_[0.0, 0.2, GOOD[0][0][2:]]), "start: joint 2 of problem 0 is 11.46 deg, outside"),
        (dict(objects=np.zeros(5)), "objects: expected shape"),
        (dict(objects=np.full(6, np.nan)), "objects: contains non-finite"),
        (dict(start=np.stack([GOOD[0][0]] * 2), goal=np.stack([GOOD[1][0]] * 3)), "different numbers of problems"),
        (dict(state_cost=lambda s: s[..., 0, 0]), "state_cost: states of shape"),
        (dict(state_cost="table"), "state_cost: expected a callable"),
        (dict(state_cost=lambda s: s[..., 0] * math.nan), "state_cost: non-finite cost of every trajectory"),
        (dict(goal_xyz=np.zeros(2)), "goal_xyz: expected shape"),
    ],
)
def test_bad_problems_are_rejected(kwargs, match):
    args = dict(start=GOOD[0][0], goal=GOOD[1][0], state_cost=TABLE_LAPTOP, objects=OBJECTS,
                config=PlannerConfig(iterations=2, n_inits=1))
    args.update(kwargs)
    with pytest.raises(PlannerInputError, match=match):
        plan(**args)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(n_waypoints=1), "n_waypoints"),
        (dict(n_upsampled=3), "n_upsampled"),
        (dict(iterations=2.5), "iterations: expected an integer"),
        (dict(lr=-1.0), "lr"),
        (dict(table="wall"), "table: expected one of"),
        (dict(efficiency_weight=math.nan), "efficiency_weight"),
        (dict(optimizer="sgd"), "optimizer"),
        (dict(dtype="float16"), "dtype"),
    ],
)
def test_bad_configs_are_rejected(kwargs, match):
    with pytest.raises(PlannerInputError, match=f"PlannerConfig.{match}"):
        PlannerConfig(**kwargs)


def test_bad_reward_specs_are_rejected():
    with pytest.raises(KeyError, match="unknown ground-truth feature 'fridge'"):
        parse_gt_spec("gt:fridge=1")
    with pytest.raises(PlannerInputError, match="weight of 'table' is not a number"):
        parse_gt_spec("gt:table=heavy")
    with pytest.raises(PlannerInputError, match="at least one"):
        parse_gt_spec("gt:")


def test_ground_truth_cost_is_the_weighted_normalised_sum():
    s = torch.tensor(make_states_np(sample_within_limits(10, 0), OBJECTS))
    got = parse_gt_spec("gt:table=2,laptop=0.5")(s)
    want = 2 * table(s) / 0.98 + 0.5 * laptop(s) / 0.3
    torch.testing.assert_close(got, want)


# --- the command line ------------------------------------------------------------------------


def _fmt(q: np.ndarray) -> str:
    return ",".join(f"{v:.6f}" for v in q)


@pytest.mark.slow
def test_cli_plans_under_a_ground_truth_spec(tmp_path):
    start, goal = GOOD
    out = tmp_path / "plan.json"
    proc = subprocess.run(
        [sys.executable, "-m", "ferl.cli.main", "plan", "--reward", "gt:table=1,laptop=1", "--start", _fmt(start[0]),
         "--goal", _fmt(goal[0]), "--iterations", "10", "--inits", "1", "--out", str(out)],
        capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    result = json.loads(out.read_text())  # --out: the JSON goes to the file, a one-line summary to stdout
    assert len(proc.stdout.strip().splitlines()) == 1 and str(out) in proc.stdout
    assert np.array(result["q"]).shape == (41, 7)
    np.testing.assert_allclose(result["q"][0], start[0], atol=1e-5)
    assert result["cost"] <= result["initial_cost"] and result["config"]["iterations"] == 10


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--reward", "gt:table=1", "--start", "1,2,3", "--goal", _fmt(GOOD[1][0])],
         "start: expected 7 comma-separated numbers, got 3"),
        (["--reward", "no/such/reward.json", "--start", _fmt(GOOD[0][0]), "--goal", _fmt(GOOD[1][0])],
         "reward: no such file"),
        (["--reward", "gt:sofa=1", "--start", _fmt(GOOD[0][0]), "--goal", _fmt(GOOD[1][0])],
         "unknown ground-truth feature 'sofa'"),
        (["--reward", "gt:table=1", "--start", _fmt(GOOD[0][0]), "--goal", _fmt(GOOD[1][0]), "--objects", "0,0"],
         "objects: expected 6 comma-separated numbers"),
    ],
)
def test_cli_reports_bad_input_cleanly(argv, message, capsys):
    from ferl.cli.main import main

    assert main(["plan", *argv, "--iterations", "1", "--inits", "1"]) == 1
    assert f"ferl plan: error: {message}" in capsys.readouterr().err


def test_a_warm_start_is_never_worse_than_its_initialisation(four):
    start, goal = four
    short = plan(start, goal, TABLE_LAPTOP, OBJECTS, PlannerConfig(iterations=8, n_inits=1))
    warm = plan(start, goal, TABLE_LAPTOP, OBJECTS, PlannerConfig(iterations=8, n_inits=1), init=short.waypoints)
    assert np.all(warm.cost <= short.cost * (1 + 1e-5))
    assert warm.cost.sum() < short.cost.sum()
    with pytest.raises(PlannerInputError, match="init: expected shape"):
        plan(start, goal, TABLE_LAPTOP, OBJECTS, QUICK, init=short.waypoints[:2])


def test_cli_plans_under_a_reward_file(tmp_path, capsys):
    """A reward saved by ferl.reward.io plans exactly like the same ground-truth spec."""
    from ferl.cli.main import main
    from ferl.reward.io import save_reward
    from ferl.reward.linear import LinearReward

    path = save_reward(tmp_path / "table_laptop.reward", LinearReward.ground_truth(("table", "laptop"), (1.0, 1.0)))
    common = ["--start", _fmt(GOOD[0][0]), "--goal", _fmt(GOOD[1][0]), "--iterations", "5", "--inits", "1"]
    assert main(["plan", "--reward", str(path), *common]) == 0
    from_file = json.loads(capsys.readouterr().out)
    assert main(["plan", "--reward", "gt:table=1,laptop=1", *common]) == 0
    from_spec = json.loads(capsys.readouterr().out)
    assert from_file["q"] == from_spec["q"] and from_file["objects"] == list(OBJECTS)


@pytest.mark.parametrize("dtype", ["float32", "float64"])
def test_a_learned_feature_plugs_in_like_a_ground_truth_one(dtype):
    """A float32 LearnedFeature network as (part of) the state cost, planner in either precision."""
    from ferl.features.learned import LearnedFeature
    from ferl.features.network import make_net
    from ferl.state import SUBSPACES

    space = SUBSPACES["27d"]
    feature = LearnedFeature(net=make_net(space.dim, (16, 16), 0), space=space.name, indices=space.indices,
                             normaliser=(0.0, 1.0), feature="untrained")
    cost = lambda s: feature.forward(s) + table(s) / 0.98  # noqa: E731
    start, goal = problems(2, seed=12)
    config = PlannerConfig(iterations=10, n_inits=1, dtype=dtype)
    result = plan(start, goal, cost, OBJECTS, config)
    line = trajectory_cost(torch.tensor(upsample(straight_line(start, goal), 41)), cost, OBJECTS, config)
    assert np.all(result.cost <= line.detach().numpy() + 1e-6)
    assert all(p.grad is None for p in feature.net.parameters()), "planning must not touch the network's gradients"


# --- devices ---------------------------------------------------------------------------------


def test_a_cuda_device_is_refused_by_name_where_there_is_none():
    if torch.cuda.is_available():
        pytest.skip("this machine has CUDA")
    with pytest.raises(PlannerInputError, match="PlannerConfig.device.*CUDA is not available"):
        PlannerConfig(device="cuda")
    with pytest.raises(PlannerInputError, match="PlannerConfig.device"):
        PlannerConfig(device="gpu0")


def test_the_cpu_device_given_explicitly_plans_the_same_bits(four):
    start, goal = four
    a = plan(start, goal, TABLE_LAPTOP, OBJECTS, QUICK)
    b = plan(start, goal, TABLE_LAPTOP, OBJECTS, PlannerConfig(iterations=30, n_inits=2, device="cpu"))
    np.testing.assert_array_equal(a.waypoints, b.waypoints)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device on this machine")
def test_plans_on_cuda_match_the_cpu_plans_within_float64_rounding(four):
    """The same problems on the GPU (float64, so that kernels' rounding stays far below the
    tolerance): the same optimum, the same cost, numpy results."""
    start, goal = four
    cpu = PlannerConfig(iterations=30, n_inits=2, dtype="float64")
    a = plan(start, goal, TABLE_LAPTOP, OBJECTS, cpu)
    b = plan(start, goal, TABLE_LAPTOP, OBJECTS, PlannerConfig(iterations=30, n_inits=2, dtype="float64", device="cuda"))
    assert isinstance(b.q, np.ndarray) and b.q.shape == a.q.shape
    np.testing.assert_allclose(b.cost, a.cost, rtol=1e-6)
    np.testing.assert_allclose(b.waypoints, a.waypoints, atol=1e-5)
