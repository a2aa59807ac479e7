"""The key space of a ferl session: every key expression a service publishes, subscribes or queries.

Everything lives under ``ferl/<session>/``; names (session, service, feature, instance) are single
key chunks of 1-:data:`MAX_NAME` letters, digits, ``_``, ``.`` and ``-`` (trace ids, ``<n>-<feature>``,
up to :data:`MAX_TRACE_ID`), matched against the whole string (``fullmatch``: no final newline slips
through as it would with ``^...$``). :data:`KEY_TABLE` is the table of ``schemas/README.md`` (a test
keeps them equal).
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from ferl.errors import FerlError

ROOT = "ferl"
NAME_PATTERN = "^[A-Za-z0-9][A-Za-z0-9_.-]*$"
"""The name pattern of every schema (the codec applies schema patterns with ``re.fullmatch``)."""
_NAME = re.compile(NAME_PATTERN)
MAX_NAME = 64
"""Longest session, service, feature or instance name (``maxLength`` in the schemas)."""
MAX_TRACE_ID = 100
"""Longest trace id: a counter, ``-`` and a feature name."""


class BadName(FerlError, ValueError):
    """A session, service, feature or trace name cannot be one key chunk."""


def check_name(what: str, value: str, max_length: int = MAX_NAME) -> str:
    """``value`` if it is a valid single key chunk (letters, digits, ``_.-``, not starting with a symbol)."""
    if not isinstance(value, str) or len(value) > max_length or not _NAME.fullmatch(value):
        shown = value if not isinstance(value, str) or len(value) <= 80 else value[:40] + "..." + value[-10:]
        n = f" ({len(value)} characters)" if isinstance(value, str) and len(value) > max_length else ""
        raise BadName(f"expected 1-{max_length} letters, digits, '_', '.', '-' (not starting with a symbol), "
                      f"got {shown!r}{n}", field=what)
    return value


def check_run_options(session: str, rerun: str, **counts: int) -> None:
    """The options every ``ferl up`` run shares: ``--session`` (empty: a generated one), ``--rerun``
    mode and positive integer counts (``traces=..., epochs=...``); errors name the option."""
    from .viz import MODES

    if session:
        check_name("--session", session)
    if rerun not in MODES:
        raise ValueError(f"--rerun: expected {', '.join(MODES[:-1])} or {MODES[-1]}, got {rerun!r}")
    for name, v in counts.items():
        if not isinstance(v, int) or v < 1:
            option = "n-traces" if name == "traces" else name
            raise ValueError(f"--{option}: expected a positive integer, got {v!r}")


KEY_TABLE: tuple[tuple[str, str, str, str], ...] = (
    # key expression, schema, who writes it, what it is
    ("ferl/<session>/sim/state", "state", "sim (put)", "full raw state at the state rate"),
    ("ferl/<session>/sim/cmd", "command", "anyone (put)", "simulator commands: targets, teleoperation, trajectory, push, objects, reset"),
    ("ferl/<session>/capture/cmd", "capture-command", "anyone (put)", "record / stop / discard / configure / delete a stored trace"),
    ("ferl/<session>/capture/ack", "trace-ack", "capture (put)", "what happened to each capture command and trace"),
    ("ferl/<session>/capture/trace/<id>", "trace", "capture (put)", "a trace, announced after it is stored durably"),
    ("ferl/<session>/capture/traces", "trace / trace-index", "capture (queryable)",
     "stored traces: one trace reply each (filters ?id=..;feature=..), or ?index for a trace-index"),
    ("ferl/<session>/feature/<name>/cmd", "feature-command", "anyone (put)", "train now / reset / configure a learner"),
    ("ferl/<session>/feature/<name>/ack", "trace-ack", "feature-learner (put)", "a learner received a trace"),
    ("ferl/<session>/feature/<name>/model", "learned-feature", "feature-learner (put)", "a learned feature, after it is stored"),
    ("ferl/<session>/feature/<name>/progress", "training-progress", "feature-learner (put)", "collecting / epochs / done"),
    ("ferl/<session>/status/<service>", "service-status", "every service (put + queryable)", "state and counters, every period and on change"),
    ("ferl/<session>/alive/<service>/<instance>", "(liveliness token)", "every service", "present while the service is ready"),
)


@dataclass(frozen=True)
class Keys:
    """Key expressions of one session."""

    session: str

    def __post_init__(self) -> None:
        check_name("session", self.session)

    @property
    def prefix(self) -> str:
        return f"{ROOT}/{self.session}"

    @property
    def sim_state(self) -> str:
        return f"{self.prefix}/sim/state"

    @property
    def sim_cmd(self) -> str:
        return f"{self.prefix}/sim/cmd"

    @property
    def capture_cmd(self) -> str:
        return f"{self.prefix}/capture/cmd"

    @property
    def capture_ack(self) -> str:
        return f"{self.prefix}/capture/ack"

    def trace(self, trace_id: str) -> str:
        return f"{self.prefix}/capture/trace/{check_name('trace id', trace_id, MAX_TRACE_ID)}"

    @property
    def traces_pattern(self) -> str:
        """Subscribe here for every announced trace."""
        return f"{self.prefix}/capture/trace/*"

    @property
    def capture_traces(self) -> str:
        """Queryable of the stored traces."""
        return f"{self.prefix}/capture/traces"

    def feature_cmd(self, name: str) -> str:
        return f"{self.prefix}/feature/{check_name('feature', name)}/cmd"

    def feature_ack(self, name: str) -> str:
        return f"{self.prefix}/feature/{check_name('feature', name)}/ack"

    def feature_model(self, name: str) -> str:
        return f"{self.prefix}/feature/{check_name('feature', name)}/model"

    def feature_progress(self, name: str) -> str:
        return f"{self.prefix}/feature/{check_name('feature', name)}/progress"

    def status(self, service: str) -> str:
        return f"{self.prefix}/status/{check_name('service', service)}"

    @property
    def status_pattern(self) -> str:
        return f"{self.prefix}/status/*"

    def alive(self, service: str, instance: str) -> str:
        return f"{self.prefix}/alive/{check_name('service', service)}/{check_name('instance', instance)}"

    def alive_pattern(self, service: str | None = None) -> str:
        return f"{self.prefix}/alive/{check_name('service', service) if service else '*'}/*"

    @staticmethod
    def last_chunk(key: str) -> str:
        return str(key).rsplit("/", 1)[-1]
