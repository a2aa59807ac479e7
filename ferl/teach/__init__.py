"""Simulated teachers: an expert giving feature traces the way a person would (App. B.1).

``expert_traces(feature, n, seed)`` -> list of FeatureTrace (high -> low, ~30 states, timestamps);
``expert_motion(feature, rng, scene, index)`` -> dense joint path ``(t, q, v0, vn, scene)`` for
teleoperating the simulated arm. See :mod:`ferl.teach.expert`.
"""

from ferl.teach.expert import ExpertConfig, ExpertMotion, TeachingFailed, expert_motion, expert_traces
from ferl.teach.protocols import FEATURES, HELD_OUT_LAPTOP, TRAIN_LAPTOPS

__all__ = ["ExpertConfig", "ExpertMotion", "TeachingFailed", "expert_motion", "expert_traces", "FEATURES",
           "HELD_OUT_LAPTOP", "TRAIN_LAPTOPS"]
