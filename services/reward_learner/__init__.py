"""The online reward learner (Alg. 3 live): ``python -m services.reward_learner`` / ``ferl serve reward-learner``."""
