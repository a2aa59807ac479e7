"""Which state messages capture takes: one sim's stream at a time, followed by its sequence numbers.

A stream is ``(instance, boot)``: the sim draws a fresh ``boot`` id at every start and counts ``seq``
from 0, so a restarted sim is a new stream even with the same ``--instance``. :class:`StreamTracker`

* locks onto the first stream it sees; states of another stream are refused (``other-sim``) while the
  current one is live, and take over once it has been silent for ``stale_after`` s (a restart);
* accepts ``seq = last + 1``, reports a gap for ``last + 1 < seq <= last + max_jump`` (lost states),
  and holds back a message that jumps further, goes backwards in ``seq`` or in sim time;
* resyncs when ``resync_after`` consecutive held-back messages agree among themselves (``seq``,
  ``seq + 1``, ...): a single spoofed or corrupt ``seq`` costs at most that many states and can never
  silence the stream.
"""

from __future__ import annotations

from dataclasses import dataclass

from ferl.capture import Gap


@dataclass(frozen=True)
class StreamConfig:
    max_jump: int = 100_000
    """Largest forward jump of ``seq`` taken as lost states (100 s at 1 kHz); beyond it, held back."""
    resync_after: int = 10
    """Consecutive held-back messages that follow each other and make the tracker resync to them."""
    stale_after: float = 2.0
    """Seconds without a state of the current stream after which another stream may take over."""


ACCEPT, HELD, OTHER = "accept", "held", "other-sim"


class StreamTracker:
    """Sequence tracking of one sim stream at a time (see the module docstring)."""

    def __init__(self, config: StreamConfig = StreamConfig()) -> None:
        self.config = config
        self.stream: tuple[str, str] | None = None
        self.last_seq: int | None = None
        self.last_time = 0.0
        self._last_seen = 0.0
        self._run_next: int | None = None
        self._run = 0
        self.counts = {"gaps": 0, "lost": 0, "restarts": 0, "resyncs": 0, "jumps": 0, "out_of_order": 0,
                       "other_sim": 0}

    @property
    def source(self) -> str | None:
        """Instance id of the current stream."""
        return self.stream[0] if self.stream else None

    @property
    def boot(self) -> str | None:
        return self.stream[1] if self.stream else None

    def push(self, seq: int, instance: str, boot: str, sim_time: float, now: float) -> tuple[str, Gap | None]:
        """(verdict, gap) of one state message; only ``accept``ed states are to be used."""
        stream = (instance, boot)
        if self.stream is None:
            self._adopt(stream, seq, now)
            self.last_time = sim_time
            return ACCEPT, None
        if stream != self.stream:
            if now - self._last_seen < self.config.stale_after:
                self.counts["other_sim"] += 1
                return OTHER, None
            gap = Gap(self.last_seq if self.last_seq is not None else -1, 0, "restart", sim_time)
            self.counts["restarts"] += 1
            self._adopt(stream, seq, now)
            self.last_time = sim_time
            return ACCEPT, gap
        assert self.last_seq is not None
        self._last_seen = now
        forward = sim_time >= self.last_time
        if seq == self.last_seq + 1 and forward:
            self._run = 0
            self.last_seq, self.last_time = seq, sim_time
            return ACCEPT, None
        if self.last_seq + 1 < seq <= self.last_seq + self.config.max_jump and forward:
            missing = seq - self.last_seq - 1
            gap = Gap(self.last_seq, missing, "gap", sim_time)
            self.counts["gaps"] += 1
            self.counts["lost"] += missing
            self._run = 0
            self.last_seq, self.last_time = seq, sim_time
            return ACCEPT, gap
        self._run = self._run + 1 if seq == self._run_next else 1
        self._run_next = seq + 1
        if self._run >= self.config.resync_after:
            gap = Gap(self.last_seq, 0, "resync", sim_time)
            self.counts["resyncs"] += 1
            self._run = 0
            self.last_seq, self.last_time = seq, sim_time
            return ACCEPT, gap
        self.counts["jumps" if seq > self.last_seq + self.config.max_jump else "out_of_order"] += 1
        return HELD, None

    def _adopt(self, stream: tuple[str, str], seq: int, now: float) -> None:
        self.stream, self.last_seq, self._last_seen, self._run, self._run_next = stream, seq, now, 0, None
        self.last_time = -float("inf")
