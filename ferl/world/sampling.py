"""Seeded samplers of arm configurations and the test states built from them.

* ``paper``: each joint i.i.d. uniform in [0, 2pi), no filtering (the paper's test set, REFERENCE_NOTES §3).
* ``realistic``: inside the hardware limits, link origins clear of the table, mount and floor, the EE
  outside the cabinet, and free of self-collision in the MuJoCo model (:mod:`ferl.world.mjcf`).
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np

from ferl.robot.fk import fk
from ferl.robot.jaco import LIMITED, LOWER, N_JOINTS, UPPER
from ferl.state import make_states
from ferl.world import scene as sc
from ferl.world.scene import DEFAULT_SCENE, Scene

TWO_PI = 2.0 * math.pi
KINDS = ("paper", "realistic")

RngLike = np.random.Generator | int | None


def _rng(rng: RngLike) -> np.random.Generator:
    if isinstance(rng, np.random.Generator):
        return rng
    if rng is None or isinstance(rng, (int, np.integer)):
        return np.random.default_rng(rng)
    raise ValueError(f"rng: expected a numpy Generator, an int seed or None, got {type(rng).__name__}")


def _check_n(n: int) -> int:
    if not isinstance(n, (int, np.integer)) or n < 0:
        raise ValueError(f"n: expected a non-negative integer, got {n!r}")
    return int(n)


def _uniform_angles(n: int, rng: np.random.Generator) -> np.ndarray:
    q = rng.random((n, N_JOINTS)) * TWO_PI
    return np.where(q >= TWO_PI, 0.0, q)  # guard the half-open interval against rounding


def sample_paper_test_configs(n: int, rng: RngLike = 0) -> np.ndarray:
    """(n, 7) joint angles, each i.i.d. uniform in [0, 2pi) (no limits, no collision filtering)."""
    return _uniform_angles(_check_n(n), _rng(rng))


def sample_within_limits(n: int, rng: RngLike = 0) -> np.ndarray:
    """(n, 7): limited joints uniform in their hardware range, continuous ones uniform in [0, 2pi)."""
    n, g = _check_n(n), _rng(rng)
    q = _uniform_angles(n, g)
    lim = LOWER + g.random((n, N_JOINTS)) * (UPPER - LOWER)
    return np.where(LIMITED, lim, q)


def _inside(points: np.ndarray, center, half) -> np.ndarray:
    return np.all(np.abs(points - np.asarray(center)) < np.asarray(half), axis=-1)


def clear_of_furniture(q: np.ndarray, margin: float = 0.0) -> np.ndarray:
    """Cheap vectorised filter per row of ``q`` (..., 7) on the link origins (numpy FK).

    Every link origin (EE = link 7 included) lies above the table surface (+ ``margin``) where it is
    over the table, outside the robot mount and above the floor; the EE is not inside the cabinet.
    """
    _, pos = fk(q)
    over_table = _inside(pos[..., :2], sc.TABLE_CENTER[:2], sc.TABLE_HALF[:2])
    ok_table = ~over_table | (pos[..., 2] > sc.TABLE_Z + margin)
    mount_half = np.asarray(sc.MOUNT_HALF) + margin
    ok_mount = ~_inside(pos, sc.MOUNT_CENTER, mount_half)
    ok_floor = pos[..., 2] > sc.FLOOR_Z + margin
    ok_cabinet = ~_inside(pos[..., -1, :], sc.CABINET_CENTER, np.asarray(sc.CABINET_HALF) + margin)
    return np.all(ok_table & ok_mount & ok_floor, axis=-1) & ok_cabinet


@lru_cache(maxsize=1)
def _jaco():
    """The MuJoCo model used for self-collision (objects are markers, so one model serves every scene)."""
    from ferl.world.mjcf import JacoModel  # imports mujoco: only when realistic configurations are sampled

    return JacoModel.create()


_CONTACT_CHUNK = 32
"""Candidates checked for self-collision at a time (so at most this many more are checked than needed)."""


def sample_realistic_configs(n: int, rng: RngLike = 0, scene: Scene = DEFAULT_SCENE, *,
                             margin: float = 0.0, batch: int = 1024, max_batches: int = 10_000) -> np.ndarray:
    """(n, 7) configurations within hardware limits, clear of the furniture, without self-collision.

    Rejection sampling in batches: the vectorised furniture filter first, then MuJoCo contacts
    (fingers open) for the survivors, until ``n`` are accepted (in draw order, so seeded runs repeat).
    Contacts are checked in draw order only until ``n`` are accepted: the draws, and hence the result
    and the generator's state afterwards, are those of checking every survivor (one MuJoCo call per
    configuration; checking whole batches of 1,024 to keep 64 made 93 % of the checks needless, 13.9
    of the 27.5 s of the Three Features task's demonstrations and ground truth). ``scene`` is accepted for symmetry with :func:`test_states`; its objects
    do not constrain the arm.
    """
    n, g = _check_n(n), _rng(rng)
    if not isinstance(scene, Scene):
        raise ValueError(f"scene: expected a ferl.world.scene.Scene, got {type(scene).__name__}")
    if batch < 1:
        raise ValueError(f"batch: expected a positive integer, got {batch!r}")
    jaco = _jaco()
    accepted: list[np.ndarray] = []
    count = 0
    for _ in range(max_batches):
        if count >= n:
            break
        q = sample_within_limits(batch, g)
        q = q[clear_of_furniture(q, margin)]
        for c0 in range(0, len(q), _CONTACT_CHUNK):
            if count >= n:
                break
            chunk = q[c0 : c0 + _CONTACT_CHUNK]
            chunk = chunk[~jaco.in_self_collision(chunk)]
            accepted.append(chunk)
            count += len(chunk)
    else:
        raise RuntimeError(f"sample_realistic_configs: only {count} of {n} accepted after {max_batches} batches")
    return np.concatenate(accepted + [np.zeros((0, N_JOINTS))])[:n]


def test_states(n: int = 10000, seed: int = 0, scene: Scene = DEFAULT_SCENE, kind: str = "paper") -> np.ndarray:
    """(n, 97) raw test states with ``scene``'s objects, configurations of sampler ``kind``."""
    if kind == "paper":
        q = sample_paper_test_configs(n, seed)
    elif kind == "realistic":
        q = sample_realistic_configs(n, seed, scene)
    else:
        raise ValueError(f"kind: expected one of {KINDS}, got {kind!r}")
    return make_states(q, scene.objects)


test_states.__test__ = False  # type: ignore[attr-defined]  # not a pytest test despite its name
