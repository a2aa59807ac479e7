"""``ferl serve reward-learner``: online FERL (Alg. 3) on the live system.

Owns the feature set (default: ground-truth coffee and table) and the cost weights (default 0, 10),
plans the task (``--task`` or ``--start``/``--goal``) with :mod:`ferl.planning` and sends it to the
sim as a trajectory (``--duration`` s). Pushes on that trajectory arrive as the sim's
``interaction`` messages (torques above per-joint thresholds, 100 Hz samples): the learner
estimates its confidence in each feature (Eq. 12); when every confidence is below ``--epsilon``
it pauses the arm and publishes a query on ``ferl/<session>/reward/query`` asking the person for
``--n-traces`` traces of the feature they meant; once capture has announced them it asks the
feature learner to train, loads the published feature, appends it with weight 0, re-applies the
stored push (Eq. 10-11: now the new feature's weight changes), puts the arm back where it paused
and executes the replanned rest of the task. Otherwise the push updates the known features and
the rest of the task is replanned at once. State (phase, features, weights, confidence, plans) on
``ferl/<session>/reward/state`` (put on change and queryable) and in
``<recordings>/<session>/reward-learner/online.json``; ``reward/cmd`` takes start / stop / reset.
Rerun: planned and executed EE paths, pushes, deformed trajectories, confidence and weights over
time, the queries, the new feature's field (see ``services/reward_learner/viz_online.py``).
"""

from __future__ import annotations

import sys

from ..common.service import ServiceContext, run_service
from .config import add_arguments, configure
from .learner import SERVICE, RewardLearner


def body(ctx: ServiceContext) -> int:
    return RewardLearner(ctx).run()


def main(argv: list[str] | None = None) -> int:
    return run_service(SERVICE, argv, description="online FERL (Alg. 3): corrections, confidence, asking for a missing feature",
                       add_arguments=add_arguments, configure=configure, body=body)


if __name__ == "__main__":
    sys.exit(main())
