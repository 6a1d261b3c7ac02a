#!/usr/bin/env python3
"""Set up an ODrive (firmware 0.5.6) for grainctl over USB, with ODrive's own package.

CANSimple 0.5.6 can neither set nor read the watchdog or the velocity ramp, and a
factory board has the watchdog off (``enable_watchdog`` False, ``watchdog_timeout``
0) and ``vel_ramp_rate`` 1.0 rev/s^2. This script writes, for each axis of one board,
what the [legs] section of the config expects, then saves and reboots the board:

- ``axis.config.can.node_id`` (axis0, axis1: the nodes of the board, in that order)
- ``axis.config.can.heartbeat_rate_ms`` (``heartbeat_period_s``)
- ``axis.config.can.encoder_rate_ms`` (``encoder_period_s``)
- ``axis.config.enable_watchdog`` True and ``axis.config.watchdog_timeout``
  (``watchdog_timeout_s``, s)
- ``axis.controller.config.vel_ramp_rate`` (``vel_ramp_rev_s2``, rev/s^2)
- ``odrv.can.config.baud_rate`` (``bitrate``)

Usage, one board plugged in by USB at a time (docs/HARDWARE.md, "ODrive setup")::

    python deploy/odrive_setup.py --config /etc/grainctl/quadruped.toml --nodes 0,1
    python deploy/odrive_setup.py --config ... --nodes 0,1 --dry-run   # show, change nothing

The ``odrive`` package (odrivetool) is not a grainctl dependency: install its 0.5
series on the machine the board is plugged into (``pip install "odrive>=0.5,<0.6"``).
grainctl checks the watchdog at every open and refuses a leg whose watchdog is off.
"""

from __future__ import annotations

import argparse
import contextlib
import math
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))  # run from a checkout

from drivers.odrive import OdriveConfig
from grainctl.config import load_settings

_INSTALL = (
    "odrive_setup.py needs ODrive's Python package (odrivetool), the 0.5 series for "
    'firmware 0.5.6: pip install "odrive>=0.5,<0.6" (it is not a grainctl dependency)'
)


def board_nodes(legs: OdriveConfig, nodes: str | None) -> list[tuple[int, ...]]:
    """The boards to set up: ``nodes`` ("0,1": axis0 is node 0, axis1 node 1) or, when
    None, every board of the config (``legs.boards``, a board per other node)."""
    if nodes is not None:
        try:
            wanted = tuple(int(n) for n in nodes.split(","))
        except ValueError:
            raise SystemExit(f"--nodes {nodes!r}: node ids separated by commas") from None
        if not (1 <= len(wanted) <= 2) or any(n not in legs.node_ids for n in wanted):
            raise SystemExit(f"--nodes {nodes!r}: one or two of legs.node_ids {legs.node_ids}")
        return [wanted]
    boards: list[tuple[int, ...]] = []
    for n in legs.node_ids:
        board = legs.board_of(n)
        if board not in boards:
            boards.append(board)
    return boards


def _set(obj: Any, path: str, name: str, value: Any, changes: list[str], write: bool) -> None:
    old = getattr(obj, name)
    same = (
        math.isclose(old, value, rel_tol=1e-6)
        if isinstance(value, float) and not isinstance(old, bool)
        else old == value
    )
    if same:
        return
    changes.append(f"{path}.{name}: {old!r} -> {value!r}")
    if write:
        setattr(obj, name, value)


def configure(odrv: Any, nodes: Sequence[int], legs: OdriveConfig, *, save: bool) -> list[str]:
    """Write ``legs``' settings to the axes of ``odrv`` (axis0 is ``nodes[0]``, axis1
    ``nodes[1]``); save when anything changed and ``save``. Returns the changes."""
    fw = (odrv.fw_version_major, odrv.fw_version_minor, odrv.fw_version_revision)
    if fw[:2] != (0, 5):
        raise SystemExit(
            f"board {odrv.serial_number:X} runs firmware {'.'.join(map(str, fw))}: grainctl "
            "speaks CANSimple 0.5.6 (0.6 is refused at open); flash 0.5.6"
        )
    changes: list[str] = []
    _set(odrv.can.config, "odrv.can.config", "baud_rate", int(legs.bitrate), changes, save)
    for i, node in enumerate(nodes):
        axis = getattr(odrv, f"axis{i}")
        name = f"axis{i}"
        can = axis.config.can
        _set(can, f"{name}.config.can", "node_id", int(node), changes, save)
        heartbeat_ms = round(legs.heartbeat_period_s * 1000)
        _set(can, f"{name}.config.can", "heartbeat_rate_ms", heartbeat_ms, changes, save)
        if hasattr(can, "encoder_rate_ms"):
            encoder_ms = round(legs.encoder_period_s * 1000)
            _set(can, f"{name}.config.can", "encoder_rate_ms", encoder_ms, changes, save)
        _set(axis.config, f"{name}.config", "enable_watchdog", True, changes, save)
        timeout = float(legs.watchdog_timeout_s)
        _set(axis.config, f"{name}.config", "watchdog_timeout", timeout, changes, save)
        ramp = float(legs.vel_ramp_rev_s2)
        ctrl = axis.controller.config
        _set(ctrl, f"{name}.controller.config", "vel_ramp_rate", ramp, changes, save)
    if changes and save and odrv.save_configuration() is False:
        raise SystemExit(f"board {odrv.serial_number:X}: save_configuration() failed")
    return changes


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--config", type=Path, help="grainctl config (default: embedded)")
    parser.add_argument("--nodes", help="node ids of axis0[,axis1] of the plugged-in board")
    parser.add_argument("--serial", help="the board's serial number (hex), when several")
    parser.add_argument("--timeout", type=float, default=10.0, help="s to find the board")
    parser.add_argument("--dry-run", action="store_true", help="show the changes only")
    args = parser.parse_args(argv)
    legs = load_settings(args.config).legs
    boards = board_nodes(legs, args.nodes)
    if len(boards) != 1:
        raise SystemExit(f"boards {boards}: name the plugged-in board's nodes with --nodes")
    try:
        import odrive  # lazily: not a grainctl dependency
    except ImportError:
        raise SystemExit(_INSTALL) from None
    find: dict[str, Any] = {"timeout": args.timeout}
    if args.serial:
        find["serial_number"] = args.serial
    odrv = odrive.find_any(**find)
    if odrv is None:
        raise SystemExit("no ODrive found over USB")
    changes = configure(odrv, boards[0], legs, save=not args.dry_run)
    verb = "would change" if args.dry_run else "changed"
    print(f"board {odrv.serial_number:X}, nodes {boards[0]}: {verb} {len(changes)} settings")
    for change in changes:
        print(f"  {change}")
    if changes and not args.dry_run:
        print("saved; rebooting the board (node ids take effect after it)")
        with contextlib.suppress(Exception):  # the USB link drops as the board reboots
            odrv.reboot()
    return 0


if __name__ == "__main__":
    sys.exit(main())
