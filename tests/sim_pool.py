"""Simulator processes (``grainctl sim``) shared by the tests of one module.

A daemon or rig on ``rig.backend = "sim"`` starts its own simulator child (2-3 s on
this machine); most tests only need a simulated rig to talk to. :func:`shared_sim`
turns a simulated-rig config into the hardware-backend config that reaches a running
simulator process of the same devices and world (its printed config, as ``grainctl
serve --config`` of it uses): the drivers run the hardware's code path, and one process
serves every test of a module that asks for the same rig. The ``shared_sims`` fixture
(tests/conftest.py, module scope) stops them at the module's end.

What a test leaves in the simulator does not reach the next one: every open of the rig
resets the GRBL board (DTR, as the real board) and re-arms the legs after clearing their
errors, and every trial resets the world with its seed. A test that injects faults into
an emulator or reads its wire log uses ``rig.backend = "sim-in-process"`` instead.
"""

from __future__ import annotations

import json
import shutil
import tempfile
import tomllib
from pathlib import Path
from typing import Any

from grainctl.config import Settings, parse_settings
from grainctl.sim_link import settings_toml

# what the simulator process is made of: two configs that agree on these share one
_SIM_SECTIONS = ("gantry", "legs", "camera", "sim", "world")


class _Sim:
    def __init__(self, settings: Settings) -> None:
        from tests.grainctl.served import SimProcess

        self.dir = Path(tempfile.mkdtemp(prefix="grainctl-test-sim-"))
        config = self.dir / "sim.toml"
        config.write_text(settings_toml(settings), encoding="utf-8")
        self.process = SimProcess(config, self.dir, self.dir / "sim.log")
        try:
            self.process.wait_up()
        except BaseException:
            self.close()
            raise
        self.printed: dict[str, Any] = tomllib.loads(
            self.process.config_out.read_text(encoding="utf-8")
        )

    @property
    def alive(self) -> bool:
        return self.process.proc.poll() is None

    def close(self) -> None:
        self.process.stop()
        shutil.rmtree(self.dir, ignore_errors=True)


class SimPool:
    """The simulator processes of the running module, one per distinct rig."""

    def __init__(self) -> None:
        self._sims: dict[str, _Sim] = {}

    def reach(self, settings: Settings) -> Settings:
        """``settings`` (a simulated-rig config) as a hardware-backend config that reaches
        a simulator process of the same rig, started if none runs."""
        doc = settings.model_dump(mode="json")
        key = json.dumps([doc["rig"]["mode"], *(doc[s] for s in _SIM_SECTIONS)], sort_keys=True)
        sim = self._sims.get(key)
        if sim is not None and not sim.alive:  # a test killed it: a fresh one
            sim.close()
            sim = None
        if sim is None:
            sim = self._sims[key] = _Sim(settings)
        printed = sim.printed
        socket = printed["rig"]["sim_socket"]
        doc["rig"] = {**doc["rig"], "backend": "hardware", "sim_socket": socket}
        if settings.rig.mode == "gantry":
            doc["gantry"] = printed["gantry"]
        doc["legs"] = printed["legs"]
        return parse_settings(doc, "the shared simulator's config")

    def close(self) -> None:
        sims, self._sims = list(self._sims.values()), {}
        for sim in sims:
            sim.close()


_pool: SimPool | None = None


def shared_sim(settings: Settings) -> Settings:
    """The config reaching a shared simulator process for ``settings`` while a module's
    pool is open (the ``shared_sims`` fixture); else ``settings`` as given (the rig then
    starts its own simulator child)."""
    if _pool is None or settings.rig.backend != "sim":
        return settings
    return _pool.reach(settings)


def open_pool() -> SimPool:
    global _pool
    assert _pool is None, "a module's simulator pool is already open"
    _pool = SimPool()
    return _pool


def close_pool() -> None:
    global _pool
    pool, _pool = _pool, None
    if pool is not None:
        pool.close()
