"""Segmentation of a state stream into feature traces: explicit buttons, rest-to-rest, trimming, resampling, gaps."""

from __future__ import annotations

import numpy as np
import pytest

from ferl.capture import (
    CaptureConfig,
    CaptureError,
    GapDetector,
    Sample,
    Segmenter,
    arc_length,
    make_trace,
    resample_path,
    trim_still,
)
from ferl.capture.segmentation import Gap
from ferl.robot.fk import fk
from ferl.sim import HOME, EEVelocity, JointVelocity, Simulator
from ferl.state import make_states

RATE = 100.0
OBJECTS = np.array([-0.2, -0.5, 0.6, -0.8, 0.0, 0.0])
Q0 = np.asarray(HOME)


def stream(moves: list[tuple[float, np.ndarray | None]], start_seq: int = 0, t0: float = 0.0) -> list[Sample]:
    """Samples at RATE: each (duration, joint velocity or None = still) in turn; q integrated from HOME."""
    q = Q0.copy()
    out, seq, t = [], start_seq, t0
    for duration, dq in moves:
        for _ in range(int(round(duration * RATE))):
            v = np.zeros(7) if dq is None else np.asarray(dq, dtype=float)
            q = q + v / RATE
            t += 1.0 / RATE
            out.append(Sample(seq, t, q.copy(), v, fk(q)[1][6], OBJECTS))
            seq += 1
    return out


def feed(seg: Segmenter, samples: list[Sample]) -> list:
    out = []
    for s in samples:
        out.extend(seg.push(s))
    return out


MOVE = np.array([0.0, 0.3, 0.0, -0.2, 0.0, 0.0, 0.0])


def test_automatic_trace_from_rest_to_rest():
    seg = Segmenter(CaptureConfig(), feature="table")
    samples = stream([(1.0, None), (1.5, MOVE), (1.0, None)])
    segments = feed(seg, samples)
    assert len(segments) == 1 and segments[0].source == "auto" and segments[0].feature == "table"
    trace = make_trace(segments[0], seg.config, "0001-table")
    assert trace.states.shape == (30, 97) and (trace.v0, trace.vn) == (1.0, 0.0)
    # still ends trimmed: from the last still sample before the motion to the first still one after it
    np.testing.assert_allclose(trace.states[0, :7], samples[99].q)
    np.testing.assert_allclose(trace.states[-1, :7], samples[249].q)
    assert trace.timestamps[0] == pytest.approx(samples[99].time)
    assert trace.timestamps[-1] == pytest.approx(samples[249].time)  # where the arm arrived (250 adds no path)
    assert trace.provenance["start_seq"] == 99 and trace.provenance["source"] == "auto"


def test_resampled_states_are_equally_spaced_along_the_path_and_match_fk():
    seg = Segmenter(CaptureConfig(n_states=25))
    (segment,) = feed(seg, stream([(0.5, None), (1.0, MOVE), (0.6, 2 * MOVE), (1.0, None)]))
    trace = make_trace(segment, seg.config, "t")
    steps = np.linalg.norm(np.diff(trace.states[:, :7], axis=0), axis=1)
    np.testing.assert_allclose(steps, steps.mean(), rtol=1e-6)  # motion twice as fast is not denser
    np.testing.assert_allclose(trace.states, make_states(trace.states[:, :7], OBJECTS), atol=1e-12)
    assert np.all(np.diff(trace.timestamps) > 0)


def test_ee_space_resampling_sees_no_motion_in_a_pure_wrist_turn():
    turn = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.8])  # joint 7 turns the hand about its own axis
    samples = stream([(0.5, None), (1.0, turn), (0.5, None)])
    q = np.array([s.q for s in samples])
    ee = np.array([s.ee for s in samples])
    assert arc_length(q, ee, "ee")[-1] < 1e-9 and arc_length(q, ee, "joint")[-1] == pytest.approx(0.8)
    with pytest.raises(CaptureError, match="no motion"):
        resample_path(q, np.arange(len(q)), np.tile(OBJECTS, (len(q), 1)), 30, ee=ee, space="ee")
    (segment,) = feed(Segmenter(CaptureConfig(space="joint")), samples)
    assert len(make_trace(segment, CaptureConfig(space="joint"), "wrist")) == 30


def test_a_trace_needs_rest_first_and_jitter_is_ignored():
    seg = Segmenter(CaptureConfig(min_path=0.05))
    # moving from the first sample: the start is unknown, so no trace; then a tiny twitch between rests
    twitch = np.array([0.0, 0.0, 0.0, 0.0, 0.1, 0.0, 0.0])
    out = feed(seg, stream([(1.0, MOVE), (1.0, None), (0.2, twitch), (1.0, None)]))
    assert out == [] and seg.ignored == 1


def test_slow_motions_do_not_start_a_trace_and_short_pauses_do_not_end_one():
    cfg = CaptureConfig(rest_speed=0.02, move_speed=0.05, rest_time=0.3)
    seg = Segmenter(cfg)
    slow = np.array([0.03, 0, 0, 0, 0, 0, 0])
    assert feed(seg, stream([(0.5, None), (1.0, slow), (0.5, None)])) == []
    out = feed(seg, stream([(0.5, None), (0.5, MOVE), (0.2, None), (0.5, MOVE), (0.5, None)]))
    assert len(out) == 1  # the 0.2 s pause is shorter than rest_time


def test_explicit_recording_with_relative_values():
    seg = Segmenter(CaptureConfig(), feature="laptop")
    feed(seg, stream([(0.5, None)]))
    seg.record(v0=0.9, vn=0.2)
    assert seg.recording and seg.recording_feature == "laptop"
    assert feed(seg, stream([(0.5, None), (1.0, MOVE), (0.5, None)], start_seq=50)) == []  # auto paused
    segment = seg.stop(vn=0.1)
    trace = make_trace(segment, seg.config, "x")
    assert segment.source == "explicit" and (trace.v0, trace.vn) == (0.9, 0.1)
    assert trace.provenance["trimmed_samples"] < trace.provenance["recorded_samples"]


def test_explicit_recording_can_be_discarded_and_misuse_is_an_error():
    seg = Segmenter()
    with pytest.raises(CaptureError, match="no recording"):
        seg.stop()
    with pytest.raises(CaptureError, match="no recording"):
        seg.discard()
    seg.record()
    with pytest.raises(CaptureError, match="already running"):
        seg.record()
    feed(seg, stream([(0.5, MOVE)]))
    assert seg.discard() == 50 and not seg.recording
    with pytest.raises(CaptureError, match="v0"):
        seg.record(v0=1.5)
    with pytest.raises(CaptureError, match="must not exceed"):
        seg.record(v0=0.2, vn=0.5)


def test_an_explicit_recording_without_motion_gives_no_trace():
    seg = Segmenter()
    seg.record()
    feed(seg, stream([(1.0, None)]))
    with pytest.raises(CaptureError, match="no motion"):
        make_trace(seg.stop(), seg.config, "still")


def test_automatic_segmentation_can_be_turned_off():
    seg = Segmenter(auto=False)
    assert feed(seg, stream([(0.5, None), (1.0, MOVE), (1.0, None)])) == []


def test_gap_detector_reports_missing_restarts_and_reordering():
    g = GapDetector()
    assert g.push(0, "a") == (True, None) and g.push(1, "a") == (True, None)
    ok, gap = g.push(5, "a", 0.5)
    assert ok and gap == Gap(1, 3, "gap", 0.5)
    assert g.push(3, "a") == (False, None) and g.out_of_order == 1
    ok, gap = g.push(0, "b")
    assert ok and gap.kind == "restart" and g.restarts == 1
    assert (g.missing, g.gaps) == (3, 1)


def test_gaps_inside_a_trace_are_recorded_in_its_provenance():
    seg = Segmenter()
    samples = stream([(0.5, None), (1.0, MOVE), (1.0, None)])
    g = GapDetector()
    kept = samples[:80] + samples[84:]  # four messages lost while moving
    out = []
    for s in kept:
        ok, gap = g.push(s.seq, "sim")
        if gap is not None:
            seg.note_gap(gap)
        out.extend(seg.push(s))
    (segment,) = out
    trace = make_trace(segment, seg.config, "gappy")
    assert trace.provenance["gaps"] == [{"after_seq": 79, "missing": 4, "kind": "gap", "time": 0.0}]
    assert trace.provenance["missing"] == 4


def test_long_recordings_are_decimated_not_unbounded():
    seg = Segmenter(CaptureConfig(max_samples=100))
    seg.record()
    feed(seg, stream([(0.5, None), (2.0, MOVE), (0.5, None)]))
    segment = seg.stop()
    assert len(segment) <= 100 and segment.decimated >= 1
    assert len(make_trace(segment, seg.config, "long")) == 30


def test_trim_still_keeps_one_still_sample_at_each_end():
    dq = np.zeros((10, 7))
    dq[3:6, 0] = 1.0
    assert trim_still(dq, 0.02) == slice(2, 7)
    with pytest.raises(CaptureError, match="no motion"):
        trim_still(np.zeros((5, 7)), 0.02)


def test_config_is_validated():
    with pytest.raises(ValueError, match="move_speed"):
        CaptureConfig(rest_speed=0.1, move_speed=0.05)
    with pytest.raises(ValueError, match="n_states"):
        CaptureConfig(n_states=1)
    with pytest.raises(ValueError, match="space"):
        CaptureConfig(space="task")


def test_segmenting_a_simulated_teleoperation():
    sim = Simulator()
    seg = Segmenter(feature="table")
    out, seq = [], 0

    def run(seconds: float) -> None:
        nonlocal seq
        for _ in range(int(seconds * 100)):
            sim.step(5)
            s = sim.state()
            out.extend(seg.push(Sample(seq, s.time, s.q, s.dq, s.ee, s.objects)))
            seq += 1

    run(0.5)
    start = sim.state().ee.copy()
    sim.apply(EEVelocity(v=(0.0, 0.0, -0.15), duration=1.0))
    run(2.0)
    sim.apply(JointVelocity(np.array([0.4, 0, 0, 0, 0, 0, 0]), duration=0.5))
    run(1.5)
    assert [s.source for s in out] == ["auto", "auto"]
    first = make_trace(out[0], seg.config, "0001-table")
    assert first.states[0, 90] == pytest.approx(start[2], abs=1e-3)
    assert first.states[-1, 90] == pytest.approx(start[2] - 0.15, abs=0.01)
    assert np.all(np.diff(first.states[:, 90]) < 1e-4)  # the table feature (EE height) decreases along it
