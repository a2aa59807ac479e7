"""Rerun logging of online FERL (on top of :mod:`services.common.viz`): plans, pushes, confidence, weights.

Entities (all in the session's one recording; times on the ``sim_time`` timeline):

| entity | content |
|---|---|
| ``world/online/plans/plan_<k>`` | EE path of plan k (the first red, replans green) |
| ``world/online/executed/plan_<k>`` | EE path the arm actually followed while executing plan k |
| ``world/online/task_plan`` | EE path of the plan from the task's start under the current weights |
| ``world/online/push/<id>`` | EE force of each 100 Hz sample of push ``id`` (arrows, 1 cm per N) and the EE during it |
| ``world/online/deformed/<id>`` | EE path of the deformed trajectory tau_H of push ``id`` (Eq. 10) |
| ``online/confidence/<feature>`` | beta-hat of each push per known feature (Eq. 12), and ``online/confidence/epsilon`` |
| ``online/weights/<feature>`` | cost weights after each update (Eq. 11) |
| ``online/query`` | the robot's questions to the person and their answers (text log) |
| ``online/features/<name>`` | the new feature's field: reachable EE positions coloured by its value |

:func:`blueprint` lays them out (world, confidence, weights, query log, feature field).
"""

from __future__ import annotations

from typing import Any, Mapping, Sequence

import numpy as np

from ..common.viz import PALETTE, SIM_TIME, Viz, arm_tab, check_name, colormap, series_color, time_panel

PLAN_COLOURS = ((220, 50, 47), (38, 170, 80), (40, 120, 220), (200, 140, 20), (150, 60, 190))


def _rec(viz: Viz | None, sim_time: float | None):
    if viz is None or not viz.enabled:
        return None
    rec = viz.recording
    rec.reset_time()
    if sim_time is not None:
        rec.set_time(SIM_TIME, duration=float(sim_time))
    return rec


def _pts(p: np.ndarray) -> np.ndarray:
    a = np.asarray(p, dtype=np.float32).reshape(-1, 3)
    return a[np.all(np.isfinite(a), axis=1)]


def tab_names(features: Sequence[str] = ()) -> list[str]:
    """The tabs of :func:`blueprint`, in order."""
    return [f"new feature: {f}" for f in features] + ["Arm"]


def blueprint(features: Sequence[str] = (), active_tab: str | None = None):
    """World with the online paths; confidence and weights over time; the query log; new features'
    fields and the arm's time series in tabs (showing ``active_tab``, default the first)."""
    import rerun.blueprint as rrb

    fields = [rrb.Spatial3DView(name=f"new feature: {f}", origin="/",
                                contents=[f"/online/features/{f}/**", "/world/scene/**", "/world/objects/**"])
              for f in features]
    right = [rrb.TimeSeriesView(name="Confidence (Eq. 12), one point per push", origin="/online/confidence"),
             rrb.TimeSeriesView(name="Weights (Eq. 11)", origin="/online/weights"),
             rrb.Tabs(*fields, arm_tab(), name="New features and arm",
                      active_tab=None if active_tab is None else tab_names(features).index(active_tab)),
             rrb.TextLogView(name="Queries and events", contents=["/online/query/**", "/events/**"])]
    return rrb.Blueprint(
        rrb.Horizontal(rrb.Spatial3DView(name="World", origin="/world"), rrb.Vertical(*right), column_shares=[3, 2]),
        time_panel(),
        collapse_panels=True,
    )


def _style(viz: Viz, entity: str, name: str, colour, *, points: bool) -> None:
    """Name and colour a series once (static); ``points``: markers too, for series with few samples."""
    import rerun as rr

    if entity in viz.styled:
        return
    viz.styled.add(entity)
    rec = viz.recording
    rec.reset_time()
    parts = [rr.SeriesLines(names=[name], colors=[colour], widths=2.0)]
    if points:
        parts.append(rr.SeriesPoints(names=[name], colors=[colour], marker_sizes=5.0, markers="circle"))
    rec.log(entity, *parts, static=True)


def send_blueprint(viz: Viz | None, features: Sequence[str] = ()) -> None:
    if viz is not None and viz.enabled:
        viz.recording.send_blueprint(blueprint(tuple(features)), make_active=False)  # a default only


def log_plan(viz: Viz | None, plan_id: int, ee: np.ndarray, *, sim_time: float | None, values: np.ndarray | None = None) -> None:
    """Plan ``plan_id``'s EE path (n, 3); coloured by ``values`` (e.g. the new feature) when given."""
    rec = _rec(viz, sim_time)
    if rec is None:
        return
    import rerun as rr

    p = _pts(ee)
    colour = PLAN_COLOURS[(plan_id - 1) % len(PLAN_COLOURS)] if plan_id > 1 else PLAN_COLOURS[0]
    rec.log(f"world/online/plans/plan_{int(plan_id)}", rr.LineStrips3D([p], radii=[0.006], colors=[colour]))
    if values is not None and len(values) == len(p):
        rec.log(f"world/online/plans/plan_{int(plan_id)}/waypoints",
                rr.Points3D(p, radii=[0.012], colors=colormap(np.asarray(values), 0.0, 1.0)))
    else:
        rec.log(f"world/online/plans/plan_{int(plan_id)}/waypoints", rr.Points3D(p, radii=[0.008], colors=[colour]))


def log_executed(viz: Viz | None, plan_id: int, ee: np.ndarray, *, sim_time: float | None) -> None:
    """The EE path the arm followed so far while executing plan ``plan_id``."""
    rec = _rec(viz, sim_time)
    p = _pts(ee)
    if rec is None or len(p) < 2:
        return
    import rerun as rr

    rec.log(f"world/online/executed/plan_{int(plan_id)}", rr.LineStrips3D([p], radii=[0.003], colors=[(250, 250, 250)]))


def log_task_plan(viz: Viz | None, ee: np.ndarray, *, sim_time: float | None) -> None:
    rec = _rec(viz, sim_time)
    if rec is None:
        return
    import rerun as rr

    rec.log("world/online/task_plan", rr.LineStrips3D([_pts(ee)], radii=[0.004], colors=[(120, 200, 255)]))


def log_push(viz: Viz | None, push_id: int, ee: np.ndarray, force: np.ndarray, *, sim_time: float | None,
             scale: float = 0.01) -> None:
    """Push ``push_id``: the EE at each sample and the force on it (arrows, ``scale`` m per N)."""
    rec = _rec(viz, sim_time)
    if rec is None:
        return
    import rerun as rr

    p = _pts(ee)
    f = np.asarray(force, dtype=np.float32).reshape(-1, 3)[: len(p)]
    every = max(1, len(p) // 10)
    base = f"world/online/push/{int(push_id)}"
    rec.log(base, rr.Arrows3D(origins=p[::every], vectors=f[::every] * scale, colors=[(255, 160, 0)], radii=[0.004]))
    rec.log(f"{base}/ee", rr.LineStrips3D([p], radii=[0.005], colors=[(255, 160, 0)]))


def log_deformed(viz: Viz | None, push_id: int, ee: np.ndarray, *, sim_time: float | None) -> None:
    rec = _rec(viz, sim_time)
    if rec is None:
        return
    import rerun as rr

    rec.log(f"world/online/deformed/{int(push_id)}",
            rr.LineStrips3D([_pts(ee)], radii=[0.004], colors=[(255, 220, 60)]))


def log_confidence(viz: Viz | None, confidence: Mapping[str, float], epsilon: float, *, sim_time: float | None) -> None:
    """beta-hat per feature (and epsilon) at one push."""
    rec = _rec(viz, sim_time)
    if rec is None:
        return
    import rerun as rr

    for name, beta in confidence.items():
        entity = f"online/confidence/{check_name('feature', name)}"
        _style(viz, entity, name, series_color(name), points=True)
        _rec(viz, sim_time).log(entity, rr.Scalars(float(min(beta, 1e6))))
    _style(viz, "online/confidence/epsilon", "epsilon", PALETTE[7], points=True)
    _rec(viz, sim_time).log("online/confidence/epsilon", rr.Scalars(float(epsilon)))


def log_weights(viz: Viz | None, names: Sequence[str], weights: Sequence[float], *, sim_time: float | None) -> None:
    rec = _rec(viz, sim_time)
    if rec is None:
        return
    import rerun as rr

    for name, w in zip(names, weights):
        entity = f"online/weights/{check_name('feature', name)}"
        _style(viz, entity, name, series_color(name), points=True)
        _rec(viz, sim_time).log(entity, rr.Scalars(float(w)))


def log_query(viz: Viz | None, text: str, *, sim_time: float | None, level: str = "WARN") -> None:
    rec = _rec(viz, sim_time)
    if rec is None:
        return
    import rerun as rr

    rec.log("online/query", rr.TextLog(str(text), level=level))


def log_feature_field(viz: Viz | None, name: str, points: np.ndarray, values: np.ndarray, *,
                      sim_time: float | None) -> None:
    """The new feature's values at reachable EE positions (the field the robot now plans with)."""
    rec = _rec(viz, sim_time)
    if rec is None:
        return
    import rerun as rr

    v = np.asarray(values, dtype=float).reshape(-1)
    rec.log(f"online/features/{check_name('feature', name)}",
            rr.Points3D(_pts(points), radii=[0.01], colors=colormap(v)), rr.AnyValues(value=v))


def log_event(viz: Viz | None, text: str, *, sim_time: float | None, **_: Any) -> None:
    if viz is not None:
        viz.log_event(text, sim_time=sim_time)
