"""Importer of the published FERL dataset (original pickles) into the project's format.

``traces_<feature>.p``: list of (n, 97) arrays stored LOW -> HIGH; imported reversed (high -> low),
object centres kept per state. ``demos_*.p``: list of (n, 7) joint-angle trajectories; imported
with their 97-D states computed by FK and the object positions of their task.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ferl.features.ground_truth import canonical_name
from ferl.features.traces import FeatureTrace
from ferl.io.format import save_trace, save_trajectory
from ferl.io.safe_pickle import load_restricted
from ferl.trajectory import Trajectory
from ferl.world.scene import DEFAULT_SCENE, Scene


def _arrays(obj: object, path: Path, width: int) -> list[np.ndarray]:
    if not isinstance(obj, (list, tuple)) or not obj:
        raise ValueError(f"{path}: expected a non-empty list of arrays, got {type(obj).__name__}")
    out = []
    for i, a in enumerate(obj):
        a = np.asarray(a, dtype=np.float64)
        if a.ndim != 2 or a.shape[1] != width:
            raise ValueError(f"{path}: item {i} has shape {a.shape}, expected (n, {width})")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"{path}: item {i} contains non-finite values")
        out.append(a)
    return out


def is_demo_file(path: str | Path) -> bool:
    return Path(path).name.startswith("demos")


def read_dataset_traces(path: str | Path, feature: str | None = None) -> list[FeatureTrace]:
    """Traces of an original ``traces_*.p`` pickle, reversed to the paper's high -> low order."""
    path = Path(path)
    if feature is None:
        feature = path.stem.removeprefix("traces_")
    arrays = _arrays(load_restricted(path), path, 97)
    return [
        FeatureTrace(
            states=a[::-1].copy(),
            feature=feature,
            name=f"{path.stem}_{i:03d}",
            provenance={"source": path.name, "index": i, "stored_order": "low_to_high", "reversed": True},
        )
        for i, a in enumerate(arrays)
    ]


def read_dataset_demos(path: str | Path, scene: Scene = DEFAULT_SCENE) -> list[Trajectory]:
    """Demonstrations of an original ``demos_*.p`` pickle with 97-D states by FK."""
    path = Path(path)
    arrays = _arrays(load_restricted(path), path, 7)
    return [
        Trajectory.from_angles(
            q, scene.objects, name=f"{path.stem}_{i:03d}", provenance={"source": path.name, "index": i}
        )
        for i, q in enumerate(arrays)
    ]


def import_dataset(path: str | Path, out: str | Path, feature: str | None = None) -> list[Path]:
    """Convert one original pickle into trace / trajectory files under ``out``; returns the files.

    Everything is read and validated before the first file is written, so a refused pickle
    writes nothing.
    """
    path, out = Path(path), Path(out)
    if is_demo_file(path):
        items = read_dataset_demos(path)
        return [save_trajectory(out / f"{t.name}.npz", t) for t in items]
    if feature is not None:
        canonical_name(feature)
    traces = read_dataset_traces(path, feature)
    return [save_trace(out / f"{t.name}.npz", t) for t in traces]
