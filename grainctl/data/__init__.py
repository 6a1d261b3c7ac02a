"""Datasets for the dynamics model: format-neutral samples, readers, the split by trial."""

from __future__ import annotations

import dataclasses
import logging
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from grainctl.data.release import LABEL_CSV, ReleaseConfig, ReleaseReport, read_release
from grainctl.data.samples import (
    DatasetError,
    DynamicsDataset,
    Provenance,
    Sample,
    fingerprint,
    split_by_trial,
)
from grainctl.representations import Preprocessing

logger = logging.getLogger(__name__)


@dataclass
class LoadedData:
    dataset: DynamicsDataset
    provenance: dict[str, Any]
    preprocessing: Preprocessing
    reports: list[ReleaseReport]


def is_release(path: Path) -> bool:
    return (path / LABEL_CSV).is_file()


def load_dataset(
    paths: Sequence[str | Path] | str | Path,
    cm_per_unit: float = 40.0,
    image_size: int = 128,
) -> LoadedData:
    """Read one or more dataset folders (release format) into one dataset.

    Trials keep their names prefixed by the folder name when several folders are given,
    so that the split by trial never mixes them up.
    """
    if isinstance(paths, str | Path):
        paths = [paths]
    if not paths:
        raise DatasetError("no dataset folder given")
    samples: list[Sample] = []
    provs: list[Provenance] = []
    reports: list[ReleaseReport] = []
    for raw in paths:
        path = Path(raw)
        if not path.is_dir():
            raise DatasetError(f"{path}: dataset folder not found")
        if not is_release(path):
            raise DatasetError(
                f"{path}: not a dataset folder (expected {LABEL_CSV} of the release format)"
            )
        data = read_release(path, ReleaseConfig(cm_per_unit=cm_per_unit, image_size=image_size))
        part = data.samples
        if len(paths) > 1:
            part = [dataclasses.replace(s, trial=f"{path.name}/{s.trial}") for s in part]
        samples.extend(part)
        provs.append(data.provenance)
        reports.append(data.report)
    provenance: dict[str, Any] = {
        "sources": [dataclasses.asdict(p) for p in provs],
        "fingerprint": fingerprint([p.fingerprint.encode() for p in provs]),
        "n_samples": len(samples),
        "kind": "+".join(sorted({p.kind for p in provs})),
        "source": ", ".join(p.source for p in provs),
    }
    preprocessing = Preprocessing(cm_per_unit=cm_per_unit, image_size=image_size)
    return LoadedData(
        DynamicsDataset(samples, preprocessing.grid), provenance, preprocessing, reports
    )


__all__ = [
    "DatasetError",
    "DynamicsDataset",
    "LoadedData",
    "Provenance",
    "ReleaseConfig",
    "ReleaseReport",
    "Sample",
    "load_dataset",
    "read_release",
    "split_by_trial",
]
