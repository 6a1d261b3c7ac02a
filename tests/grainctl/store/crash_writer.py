"""Child process for the SIGKILL test: records steps in a loop until killed.

Prints ``trial <id>`` once the trial is committed and ``step <i>`` after each
``add_step`` returns (that is, after the step is durable).
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

from grainctl.store import ObstaclePos, TrialStore


def frame(trial_id: int, index: int) -> np.ndarray:
    """The deterministic ``(240, 320)`` uint16 mm frame of a step."""
    rng = np.random.default_rng(trial_id * 100_003 + index)
    return rng.integers(0, 1200, size=(240, 320), dtype=np.uint16)


def main() -> None:
    store = TrialStore(Path(sys.argv[1]))
    trial_id = store.create_trial("collect", "random", seed=int(sys.argv[2])).id
    print(f"trial {trial_id}", flush=True)
    for i in range(100_000):
        store.add_step(
            trial_id,
            frame(trial_id, i),
            action_index=i % 15,
            obstacles_before=[ObstaclePos(0, float(i), 1.0)],
            predictions=[i],
        )
        print(f"step {i}", flush=True)


if __name__ == "__main__":
    main()
