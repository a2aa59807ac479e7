"""Shared fixtures: the published dataset in ../shared (tests that need it skip without it)."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

os.environ.setdefault("OMP_NUM_THREADS", "1")
try:
    import torch

    torch.set_num_threads(1)
except ImportError:  # pragma: no cover
    pass

ROOT = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("FERL_SHARED", ROOT.parent / "shared"))
DATASET = SHARED / "data" / "ferl-dataset"


@pytest.fixture(scope="session")
def dataset_dir() -> Path:
    if not (DATASET / "traces_laptop.p").exists():
        pytest.skip(f"published FERL dataset not found at {DATASET} (set FERL_SHARED to ../shared)")
    return DATASET
