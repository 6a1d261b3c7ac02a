"""The one configuration file, parsed into validated, frozen settings.

Each device section is the driver's own config dataclass, wrapped by pydantic so
that types are checked, ranges are checked by the dataclass itself, and unknown
keys are rejected. A bad file stops start-up with a :class:`ConfigError` naming
the key and the reason.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import tomllib
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal, TypeAlias, TypeVar
from urllib.parse import urlsplit

import pydantic
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from drivers.grbl import GrblConfig
from drivers.odrive import OdriveConfig
from drivers.realsense import CameraConfig
from drivers.sim.granular import GranularConfig
from drivers.sim.rig import SimConfig
from grainctl.errors import ConfigError
from grainctl.perception.config import PerceptionConfig

DATA_DIR_ENV = "GRAINCTL_DATA_DIR"
# the legs' default CAN interface (drivers.odrive.OdriveConfig): python-can's bus inside
# one process, which only the simulated rig's emulated boards are on
SIM_CAN_INTERFACE = OdriveConfig().interface

_T = TypeVar("_T")
_STRICT = ConfigDict(extra="forbid")


def _checked(cls: type[_T]) -> type[_T]:
    """A pydantic view of a driver's frozen dataclass that rejects unknown keys."""
    assert dataclasses.is_dataclass(cls)
    return pydantic.dataclasses.dataclass(cls, config=_STRICT, frozen=True)  # type: ignore[return-value]


if TYPE_CHECKING:  # the type checker sees the drivers' dataclasses themselves
    _Gantry: TypeAlias = GrblConfig
    _Legs: TypeAlias = OdriveConfig
    _Camera: TypeAlias = CameraConfig
    _World: TypeAlias = GranularConfig
    _Sim: TypeAlias = SimConfig
    _Perception: TypeAlias = PerceptionConfig
else:
    _Gantry = _checked(GrblConfig)
    _Legs = _checked(OdriveConfig)
    _Camera = _checked(CameraConfig)
    _World = _checked(GranularConfig)
    _Sim = _checked(SimConfig)
    _Perception = _checked(PerceptionConfig)


class RigSettings(BaseModel):
    model_config = _STRICT
    # "sim": every device is an emulator speaking the real wire protocol, in a child
    # process (`grainctl sim`) reached as the hardware's devices are (pty, slcan, the
    # camera's frames in shared memory); "hardware": the rig. "sim-in-process": the same
    # emulators in this interpreter, for what needs their objects or the world's clock
    # here (fault-injection tests, `bench devices`, the full-stack `evaluate`); the
    # daemon is served on "sim".
    backend: Literal["sim", "sim-in-process", "hardware"] = "sim"
    # On "hardware": the control socket of a running `grainctl sim` (its printed config
    # sets it). The camera is then that process's depth frames, read from shared memory
    # into a software_device, and the simulated world's commands (reset, placing
    # obstacles, ground truth) go there. Empty: a real rig.
    sim_socket: str = ""
    # "gantry": one leg on the 2-axis gantry; "quadruped": the front legs, no gantry.
    mode: Literal["gantry", "quadruped"] = "gantry"
    data_dir: str = Field(default="data", min_length=1)
    # torch's intra-op threads for the dynamics model's decisions. 1 leaves the other
    # cores to the control loop, the drivers and the HTTP server: with 2 threads on a
    # 2-core machine a decision took both cores and the API's tail latency grew with it
    # (`grainctl bench api`).
    model_threads: int = Field(default=1, ge=1, le=256)
    # the model's number format: "auto" takes bf16 where the CPU multiplies it natively
    # (AMX, AVX512-BF16, ARM BF16) and fp32 elsewhere; "bf16" or "fp32" forces one
    model_dtype: Literal["auto", "bf16", "fp32"] = "auto"
    # "quadruped": where each leg of legs.node_ids (in that order) stands, slope (u, v) cm
    # of its axis (grainctl.trials.profiles.quadruped_settings: the grid locations the
    # dynamics model saw excavations at). The gantry's leg rides the carriage: empty.
    leg_positions_cm: tuple[tuple[float, float], ...] = ()

    @property
    def on_simulator(self) -> bool:
        """One of the simulated backends: the world and its devices are this config's."""
        return self.backend in ("sim", "sim-in-process")

    @property
    def simulated(self) -> bool:
        """The devices are the simulator's, in this process or another."""
        return self.backend != "hardware" or bool(self.sim_socket)


class ApiSettings(BaseModel):
    model_config = _STRICT
    host: str = "127.0.0.1"  # loopback unless told otherwise
    port: int = Field(default=8000, ge=1, le=65535)
    # Bearer token for mutating endpoints; $GRAINCTL_API_TOKEN overrides it, and
    # when both are empty a token is generated at start and printed once.
    token: str = ""
    cors_origins: tuple[str, ...] = ()  # CORS is off unless origins are listed


NOTIFY_SECRET_ENV = "GRAINCTL_NOTIFY_SECRET"
# what a webhook may be sent for: a trial's end as ``trial.<its status>``, a latched fault,
# a latched e-stop, the trial queue run to its end (README "Notifications")
NOTIFY_EVENTS = (
    "trial.completed",
    "trial.aborted",
    "trial.fault",
    "trial.estopped",
    "trial.interrupted",
    "fault",
    "estop",
    "queue.finished",
)


class NotifySettings(BaseModel):
    """Webhooks: each event is POSTed as signed JSON to every URL (off while none)."""

    model_config = _STRICT
    urls: tuple[str, ...] = ()
    # the HMAC-SHA256 key of the signature; $GRAINCTL_NOTIFY_SECRET overrides it, so the
    # secret can stay out of a config file that is shared or checked in
    secret: str = ""
    events: tuple[str, ...] = ()  # empty: all of NOTIFY_EVENTS
    timeout_s: float = Field(default=5.0, gt=0, le=60)
    tries: int = Field(default=3, ge=1, le=10)
    backoff_s: float = Field(default=1.0, ge=0, le=60)  # doubled after each failed try
    queue_size: int = Field(default=100, ge=1, le=10000)  # per URL; more are dropped
    shutdown_grace_s: float = Field(default=2.0, ge=0, le=30)

    @pydantic.field_validator("urls")
    @classmethod
    def _http_urls(cls, urls: tuple[str, ...]) -> tuple[str, ...]:
        for url in urls:
            parts = urlsplit(url)
            try:
                parts.port  # noqa: B018 (its parsing is the check)
            except ValueError:
                raise ValueError(f"{url!r}: the port is not a number within 0-65535") from None
            if parts.scheme not in ("http", "https") or not parts.hostname:
                raise ValueError(f"{url!r} is not an http:// or https:// URL with a host")
        return urls

    @pydantic.field_validator("events")
    @classmethod
    def _known_events(cls, events: tuple[str, ...]) -> tuple[str, ...]:
        unknown = [e for e in events if e not in NOTIFY_EVENTS]
        if unknown:
            raise ValueError(f"unknown events {unknown}; known: {', '.join(NOTIFY_EVENTS)}")
        return events

    def resolved_secret(self) -> str:
        return os.environ.get(NOTIFY_SECRET_ENV) or self.secret


class Settings(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)
    rig: RigSettings = RigSettings()
    api: ApiSettings = ApiSettings()
    notify: NotifySettings = NotifySettings()
    gantry: _Gantry = _Gantry()
    legs: _Legs = _Legs()
    camera: _Camera = _Camera()
    sim: _Sim = _Sim()
    world: _World = _World()
    perception: _Perception = _Perception()

    @pydantic.model_validator(mode="after")
    def _shared_facts(self) -> Settings:
        """Where two sections state one fact of the rig, they must agree: the simulated
        world (where the simulator runs from this config) and perception both know the
        tank's size and where the gantry's origin lies on the slope. A real rig names its
        CAN adapter: the legs' default interface is the simulator's in-process bus. A
        quadruped names where each of its legs stands; the simulated world stands them
        there (:func:`grainctl.rig.world_config`)."""
        self._check_leg_positions()
        if not self.rig.simulated:
            if self.legs.interface == SIM_CAN_INTERFACE:
                raise ValueError(
                    "legs.interface: a real rig (rig.backend = 'hardware') names its CAN "
                    "adapter (socketcan, pcan, slcan, ...; see docs/HARDWARE.md); "
                    f"{SIM_CAN_INTERFACE!r}, the default, is python-can's in-process bus, "
                    "which no leg is on"
                )
            return self
        if self.rig.backend == "hardware":
            # a running simulator reached as hardware (rig.sim_socket): its world is in
            # its own config, checked there
            return self
        w, p = self.world, self.perception
        if p.tank_cm != (w.tank_cm, w.tank_cm):
            raise ValueError(
                f"perception.tank_cm {list(p.tank_cm)} and world.tank_cm {w.tank_cm} must "
                "describe the same tank"
            )
        if tuple(p.gantry_origin_cm) != tuple(w.gantry_origin_cm):
            raise ValueError(
                f"perception.gantry_origin_cm {list(p.gantry_origin_cm)} and "
                f"world.gantry_origin_cm {list(w.gantry_origin_cm)} must be the same point"
            )
        if self.rig.mode == "quadruped":
            given = (w.gantry_leg_nodes, w.fixed_leg_nodes, w.fixed_leg_u_cm, w.fixed_leg_v_cm)
            d = _World()
            unset = (d.gantry_leg_nodes, d.fixed_leg_nodes, d.fixed_leg_u_cm, d.fixed_leg_v_cm)
            placed = (
                (),
                tuple(self.legs.node_ids),
                tuple(u for u, _ in self.rig.leg_positions_cm),
                tuple(v for _, v in self.rig.leg_positions_cm),
            )
            if given not in (unset, placed):
                raise ValueError(
                    "world: the simulated quadruped stands its legs where "
                    "rig.leg_positions_cm says; leave world.gantry_leg_nodes and "
                    "world.fixed_leg_* out, or state the same legs "
                    f"(fixed_leg_nodes = {list(self.legs.node_ids)}, legs.node_ids)"
                )
        return self

    def _check_leg_positions(self) -> None:
        where, nodes = self.rig.leg_positions_cm, self.legs.node_ids
        if self.rig.mode == "gantry":
            if where:
                raise ValueError(
                    "rig.leg_positions_cm: the gantry's leg rides the carriage; leave it empty"
                )
            return
        if len(where) != len(nodes):
            raise ValueError(
                f"rig.leg_positions_cm: the quadruped names where each of legs.node_ids "
                f"{list(nodes)} stands, slope [u, v] cm each, in that order ({len(where)} given)"
            )
        u_max, v_max = self.perception.tank_cm
        for u, v in where:
            if not (0.0 <= u <= u_max and 0.0 <= v <= v_max):
                raise ValueError(
                    f"rig.leg_positions_cm: [{u}, {v}] is outside the tank "
                    f"(perception.tank_cm {list(self.perception.tank_cm)})"
                )

    def data_dir(self, base: Path | None = None) -> Path:
        """The data directory: ``$GRAINCTL_DATA_DIR`` if set, else ``rig.data_dir``
        (relative paths are relative to ``base``, the config file's folder)."""
        raw = os.environ.get(DATA_DIR_ENV) or self.rig.data_dir
        path = Path(raw).expanduser()
        if not path.is_absolute() and base is not None:
            path = base / path
        return path


def _describe(err: ValidationError) -> str:
    lines = []
    for e in err.errors():
        key = ".".join(str(p) for p in e["loc"])
        msg = e["msg"].removeprefix("Value error, ")
        if e["type"] in ("extra_forbidden", "unexpected_keyword_argument"):
            msg = "unknown key"
        # checks across sections (no location) name their keys themselves
        lines.append(f"{key}: {msg}" if key else msg)
    return "; ".join(lines)


def parse_settings(data: dict[str, Any], source: str = "<config>") -> Settings:
    try:
        return Settings.model_validate(data)
    except ValidationError as err:
        raise ConfigError(f"{source}: {_describe(err)}") from None


def config_base(path: Path | str | None) -> Path:
    """The folder a config's relative paths (``rig.data_dir``) are relative to: the
    config file's, or the working directory when none was given."""
    return Path(path).resolve().parent if path is not None else Path.cwd()


def load_settings(path: Path | str | None = None) -> Settings:
    """Read and validate a TOML config file (None: the defaults, which live in the code)."""
    if path is None:
        return Settings()
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as err:
        raise ConfigError(f"{path}: cannot read config file: {err.strerror or err}") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"{path}: not valid TOML: {err}") from None
    return parse_settings(data, str(path))


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if not math.isfinite(v):
            raise ValueError(f"{v!r} has no TOML form here")
        return repr(float(f"{v:.12g}"))  # 0.9, not 0.8999999999999999 (3 x 0.3)
    if isinstance(v, str):
        return json.dumps(v)  # a JSON string is a TOML basic string
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    raise ValueError(f"{v!r} has no TOML form here")


def settings_toml(settings: Settings, *, header: str = "", exclude: tuple[str, ...] = ()) -> str:
    """The settings as a TOML config file (every key written but the sections in
    ``exclude``; None values left out)."""
    lines = [f"# {line}" for line in header.splitlines()]
    for section, values in settings.model_dump(mode="json").items():
        if section in exclude:
            continue
        if isinstance(values, dict) and any(isinstance(v, dict) for v in values.values()):
            raise ValueError(f"[{section}] has a nested table")
        lines.append(f"\n[{section}]")
        for key, value in values.items():
            if value is not None:
                lines.append(f"{key} = {_toml_value(value)}")
    return "\n".join(lines) + "\n"


DUMP_HEADER = """grainctl settings: every key, at the values in effect (`grainctl config dump`).
A config file needs only the keys it changes: the others keep these defaults."""


def dump_settings(settings: Settings | None = None) -> str:
    """The whole settings (the defaults when None) as a TOML config file that loads back
    to the same settings."""
    return settings_toml(settings if settings is not None else Settings(), header=DUMP_HEADER)
