"""The simulated expert teacher (ferl.teach): protocols of App. B.1 checked against the ground truth.

Budget: about 25 s (a few traces per feature, generated once per session).
"""

from __future__ import annotations

import numpy as np
import pytest

from ferl.features.ground_truth import ground_truth
from ferl.robot.fk import fk
from ferl.robot.jaco import within_limits
from ferl.teach import FEATURES, HELD_OUT_LAPTOP, TRAIN_LAPTOPS, expert_motion, expert_traces
from ferl.teach.ik import IKConfig, jacobian, so3_log, solve_ik
from ferl.teach.motion import monotone_fraction
from ferl.teach.protocols import BETWEEN_KINDS, PLANNERS, UnreachablePlan, default_scene, proxemics_radius
from ferl.world.scene import BETWEEN_OBJECTS_SCENE, LAPTOP_MOVING, TABLE_Z

N_PER_FEATURE = 3


@pytest.fixture(scope="module")
def traces():
    return {f: expert_traces(f, N_PER_FEATURE, seed=0) for f in FEATURES}


def test_jacobian_matches_finite_differences():
    q = np.array([2.9, 1.8, 4.3, 2.4, 3.3, 3.5, 2.2])
    p, r, j = jacobian(q)
    rot, pos = fk(q)
    assert np.allclose(p, pos[-1]) and np.allclose(r, rot[-1])
    eps = 1e-6
    for k in range(7):
        dq = np.zeros(7)
        dq[k] = eps
        p2, r2, _ = jacobian(q + dq)
        assert np.allclose(j[:3, k], (p2 - p) / eps, atol=1e-5)
        assert np.allclose(j[3:, k], so3_log(r2 @ r.T) / eps, atol=1e-5)


def test_ik_reaches_a_pose_within_limits():
    q0 = np.array([2.9, 1.8, 4.3, 2.4, 3.3, 3.5, 2.2])
    p, r, _ = jacobian(q0 + 0.3)
    res = solve_ik(p, r, q0, q_rest=q0, config=IKConfig())
    assert res.converged and res.pos_error < 1e-3 and res.rot_error < 1e-2
    assert within_limits(res.q)


@pytest.mark.slow
def test_traces_are_deterministic_and_independent_of_n():
    a = expert_traces("laptop", 2, seed=5)
    b = expert_traces("laptop", 1, seed=5)
    assert np.array_equal(a[0].states, b[0].states) and np.array_equal(a[0].timestamps, b[0].timestamps)
    c = expert_traces("laptop", 1, seed=6)
    assert not np.array_equal(a[0].states, c[0].states)
    assert a[0].provenance["seed"] == 5 and a[0].provenance["index"] == 0


@pytest.mark.parametrize("feature", FEATURES)
@pytest.mark.slow
def test_start_high_end_low_and_about_30_states(traces, feature):
    # The protocol starts where the feature is highly expressed and ends where it is (about) zero.
    start_min = {"table": 0.5, "coffee": 0.9}.get(feature, 0.8)  # table: person starts "up at a height"
    end_max = {"table": 0.15}.get(feature, 0.1)  # table: the hand stops a few cm above the surface
    for t in traces[feature]:
        assert 26 <= len(t) <= 34
        g = ground_truth(feature, t.states, normalised=True)
        if feature == "coffee":
            g = g / 2.0  # 1 - R[2,0] ranges over [0, 2]
        if t.v0 == t.vn:  # between objects along the segment: constant at the maximum
            assert g.min() > 0.8
            continue
        assert g[0] >= start_min * t.v0, (t.name, g[0])
        assert g[-1] <= end_max + t.vn, (t.name, g[-1])
        assert np.all(np.diff(t.timestamps) > 0) and t.feature
        assert t.provenance["teacher"] == "simulated_expert"


def test_traces_are_noisy_like_a_person(traces):
    # The published traces have 85-91 % monotone ground-truth steps; ours lie in a band around it.
    fr = [monotone_fraction(ground_truth(f, t.states)) for f in FEATURES for t in traces[f] if t.v0 > t.vn]
    assert 0.75 <= np.mean(fr) <= 0.97
    assert min(fr) < 1.0


@pytest.mark.slow
def test_motion_respects_limits_table_and_speed():
    m = expert_motion("table", np.random.default_rng(3))
    t, q, v0, vn, scene = m
    assert q.shape == (len(t), 7) and np.all(np.diff(t) > 0)
    assert np.all(within_limits(q))
    _, pos = fk(q)
    assert pos[..., 2].min() > TABLE_Z  # every link origin above the table surface
    assert pos[-1, -1, 2] < TABLE_Z + 0.15  # the table trace ends just above the table
    speed = np.abs(np.diff(q, axis=0)).max(0) / np.diff(t).min()
    assert np.all(speed <= 0.86)  # JACO2 actuator limits (0.65 / 0.85 rad/s)
    ee_speed = np.linalg.norm(np.diff(pos[:, -1], axis=0), axis=1) / np.diff(t)
    assert 0.02 < ee_speed.mean() < 0.25


def test_coffee_turns_the_cup_from_upside_down_to_upright(traces):
    for t in traces["coffee"]:
        r20 = t.states[:, 61 + 6]
        assert r20[0] < -0.9 and r20[-1] > 0.9


def test_between_objects_relative_values_follow_the_ground_truth():
    # The ground truth is a 0.25 m capsule around the segment O1O2: along it v0 = vn = 1.
    rng = np.random.default_rng(0)
    seen = {}
    for i in range(40):
        try:
            plan = PLANNERS["between_objects"](rng, BETWEEN_OBJECTS_SCENE, i)
        except UnreachablePlan:
            continue
        assert plan.kind == BETWEEN_KINDS[i % len(BETWEEN_KINDS)]
        seen.setdefault(plan.kind, []).append((plan.v0, plan.vn))
        for pose, v in ((plan.poses[0], plan.v0), (plan.poses[-1], plan.vn)):
            from ferl.teach.protocols import _pose_state

            gt = float(ground_truth("between_objects", _pose_state(pose.pos, pose.rot, plan.scene), normalised=True))
            assert abs(gt - v) <= 0.05 + 1e-9  # rounded to 10 %
    assert set(seen) == set(BETWEEN_KINDS)
    assert all(v == (1.0, 1.0) for v in seen["along_line"])
    assert all(v0 == 1.0 and vn == 0.0 for v0, vn in seen["turn_away"])
    assert any(vn > 0 for _, vn in seen["object_radial"])  # some stop half-way and say so
    assert any(v0 < 1 for v0, _ in seen["perpendicular"])  # some start beside the line


def test_test_laptop_location_never_uses_the_held_out_laptop(traces):
    held = LAPTOP_MOVING[HELD_OUT_LAPTOP]
    assert held not in TRAIN_LAPTOPS and len(TRAIN_LAPTOPS) == len(LAPTOP_MOVING) - 1
    positions = {tuple(default_scene("test_laptop_location", i, np.random.default_rng(1)).object_b) for i in range(60)}
    assert positions == set(TRAIN_LAPTOPS)
    for t in traces["test_laptop_location"]:
        assert tuple(t.states[0, 94:97]) in set(TRAIN_LAPTOPS)
        assert np.all(t.states[:, 91:97] == t.states[0, 91:97])


def test_proxemics_contour_is_three_times_longer_in_front():
    assert proxemics_radius(0.0) == pytest.approx(0.3)
    assert proxemics_radius(np.pi / 2) == pytest.approx(0.9)


def test_unknown_feature_is_a_clear_error():
    with pytest.raises(KeyError, match="no teaching protocol"):
        expert_traces("efficiency", 1)
    with pytest.raises(ValueError, match="n:"):
        expert_traces("laptop", 0)
