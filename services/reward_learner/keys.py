"""Keys of the online reward learner (and the sim's interactions), under ``ferl/<session>/``."""

from __future__ import annotations

from dataclasses import dataclass

from ..common.keys import Keys
from ..sim.interaction import interaction_key, progress_key


@dataclass(frozen=True)
class OnlineKeys:
    """Key expressions of online FERL in one session (see ``schemas/README.md``)."""

    keys: Keys

    @classmethod
    def of(cls, session: str) -> "OnlineKeys":
        return cls(Keys(session))

    @property
    def interaction(self) -> str:
        """``sim/interaction``: pushes detected by the sim (schema ``interaction``)."""
        return interaction_key(self.keys)

    @property
    def progress(self) -> str:
        """``sim/interaction/progress``: a push in progress, its samples so far (schema ``interaction``)."""
        return progress_key(self.keys)

    @property
    def cmd(self) -> str:
        """``reward/cmd``: start / stop / reset (schema ``reward-command``)."""
        return f"{self.keys.prefix}/reward/cmd"

    @property
    def state(self) -> str:
        """``reward/state``: the learner's state, put on every change and served as a queryable (``reward-state``)."""
        return f"{self.keys.prefix}/reward/state"

    @property
    def query(self) -> str:
        """``reward/query``: asking the person for a new feature (``feature-query``)."""
        return f"{self.keys.prefix}/reward/query"

    @property
    def models(self) -> str:
        """Every learned feature (``feature/*/model``)."""
        return f"{self.keys.prefix}/feature/*/model"
