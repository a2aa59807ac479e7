"""ferl/errors.py: one root for every error, with the field it names."""

from __future__ import annotations

import pytest

from ferl.capture import CaptureConfig, CaptureError
from ferl.errors import FerlError
from ferl.features.learned import BadModel
from ferl.features.traces import InvalidTrace
from ferl.io.format import BadFile
from ferl.io.safe_pickle import UnsafePickle
from ferl.planning.trajopt import PlannerInputError
from ferl.reward.io import BadReward
from ferl.reward.linear import InvalidReward
from ferl.reward.online import InvalidCorrection
from ferl.sim.commands import CommandError
from ferl.sim.interaction import InteractionConfig, InteractionError
from ferl.teach.expert import TeachingFailed
from ferl.teach.protocols import UnreachablePlan
from services.common.bus import BusError
from services.common.codec import CodecError, SchemaViolation
from services.common.keys import BadName, check_name
from services.common.service import ConfigError
from services.common.supervisor import ServiceFailed
from services.common.viz import RerunConfigError
from services.reward_learner.learner import RewardLearnerError
from services.scenarios.online import ScenarioError
from services.teacher.teleop import TeachingError

KEPT_BASES = {
    CaptureError: ValueError, BadModel: ValueError, InvalidTrace: ValueError, BadFile: ValueError,
    UnsafePickle: ValueError, PlannerInputError: ValueError, BadReward: ValueError, InvalidReward: ValueError,
    InvalidCorrection: ValueError, CommandError: ValueError, InteractionError: ValueError,
    TeachingFailed: RuntimeError, UnreachablePlan: ValueError, BusError: ValueError, CodecError: ValueError,
    SchemaViolation: ValueError, BadName: ValueError, ConfigError: ValueError, ServiceFailed: RuntimeError,
    RerunConfigError: ValueError, RewardLearnerError: RuntimeError, ScenarioError: RuntimeError,
    TeachingError: RuntimeError,
}


@pytest.mark.parametrize("cls", list(KEPT_BASES), ids=lambda c: c.__name__)
def test_every_error_is_a_ferl_error_and_keeps_its_base(cls):
    assert issubclass(cls, FerlError) and issubclass(cls, KEPT_BASES[cls])


def test_the_message_names_the_field_and_the_problem():
    exc = ConfigError("expected a positive rate, got 0", field="--rate")
    assert str(exc) == "--rate: expected a positive rate, got 0"
    assert (exc.field, exc.problem) == ("--rate", "expected a positive rate, got 0")
    assert FerlError("no field").field is None and str(FerlError("no field")) == "no field"
    assert CodecError("bad", "too-large").reason == "too-large" and CodecError("bad").field is None


def test_config_dataclasses_carry_the_field_they_reject():
    with pytest.raises(CaptureError) as info:
        CaptureConfig(rest_speed=-1.0)
    assert info.value.field == "CaptureConfig.rest_speed" and str(info.value).startswith("CaptureConfig.rest_speed: ")
    with pytest.raises(InteractionError) as info:
        InteractionConfig(release=0.0)
    assert info.value.field == "InteractionConfig.release"
    with pytest.raises(BadName) as info:
        check_name("--session", "a/b")
    assert info.value.field == "--session" and "'a/b'" in info.value.problem
