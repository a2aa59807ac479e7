"""Reward learning on top of features: linear rewards (Sec. 5.1), offline FERL (Alg. 2), deep MaxEnt IRL.

Costs convention: every reward here is stored as a state cost c(s) (what the planner minimises);
the reward is r(s) = -c(s). See :mod:`ferl.reward.linear`.
"""

from ferl.reward.linear import GroundTruthFeature, InvalidReward, LinearReward

__all__ = ["GroundTruthFeature", "InvalidReward", "LinearReward"]
