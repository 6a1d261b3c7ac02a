"""Fixtures for the trial store tests: a store in a temp folder and synthetic depth frames."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest

from grainctl.store import FileOps, TrialStore


def synthetic_depth(seed: int, shape: tuple[int, int] = (480, 640)) -> np.ndarray:
    """``(H, W)`` uint16 mm: a tilted slope 560-640 mm, one nearer bump, noise, a few holes."""
    rng = np.random.default_rng(seed)
    h, w = shape
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    depth = 560.0 + 80.0 * yy / h + rng.normal(0.0, 1.5, shape)
    cx, cy = rng.uniform(200, 440), rng.uniform(150, 330)
    r2 = (xx - cx) ** 2 + (yy - cy) ** 2
    depth -= np.where(r2 < 25.0**2, np.sqrt(np.maximum(25.0**2 - r2, 0.0)), 0.0)
    out = np.rint(depth).astype(np.uint16)
    out[rng.random(shape) < 0.002] = 0
    return out


@pytest.fixture
def depth_frame() -> Callable[[int], np.ndarray]:
    return synthetic_depth


@pytest.fixture
def file_ops() -> FileOps:
    return FileOps()


@pytest.fixture
def store_root(tmp_path: Path) -> Path:
    return tmp_path / "store"


@pytest.fixture
def store(store_root: Path, file_ops: FileOps) -> Iterator[TrialStore]:
    s = TrialStore(store_root, file_ops=file_ops)
    yield s
    s.close()
