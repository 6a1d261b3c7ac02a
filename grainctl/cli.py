"""The ``grainctl`` command line. Subcommands import what they need lazily."""

from __future__ import annotations

import argparse
import importlib
import json
import logging
import sys
from collections.abc import Sequence
from pathlib import Path

from grainctl.errors import GrainctlError

BENCHES = ("devices", "sim", "perception", "model", "api", "trial", "heldout", "soak")
# Modules that add their own subcommands with ``register(subparsers)``; each imports
# its heavy dependencies (torch, the rig) only inside its handlers.
PLUGINS = (
    "grainctl.model.cli",
    "grainctl.client",
    "grainctl.queue_cli",
    "grainctl.trials.cli",
    "grainctl.record",
    "grainctl.tokens",
)


def _add_config(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--config", type=Path, default=None, help="TOML config (default: the built-in defaults)"
    )


def _cmd_check_config(args: argparse.Namespace) -> int:
    from grainctl.config import load_settings

    settings = load_settings(args.config)
    print(json.dumps(settings.model_dump(mode="json"), indent=2))
    return 0


def _cmd_config_dump(args: argparse.Namespace) -> int:
    from grainctl.config import dump_settings, load_settings

    text = dump_settings(load_settings(args.config))
    if args.output is None:
        sys.stdout.write(text)
    else:
        args.output.write_text(text, encoding="utf-8")
    return 0


def _cmd_bench(args: argparse.Namespace) -> int:
    module = importlib.import_module(f"bench.{args.name}")
    # Options after the name: --json and --quick are the command's; the rest go to the
    # benchmark's own parse_options (bench heldout --data DIR ...).
    rest = [o for o in args.options if o not in ("--json", "--quick")]
    compact = args.json or "--json" in args.options
    quick = args.quick or "--quick" in args.options
    kwargs: dict[str, object] = {}
    if rest:
        parse = getattr(module, "parse_options", None)
        if parse is None:
            raise GrainctlError(f"bench {args.name} takes no options: {' '.join(rest)}")
        kwargs = parse(rest)
    result = module.run(quick=quick, **kwargs)
    print(json.dumps(result, indent=None if compact else 2, sort_keys=True))
    return 0


def _cmd_serve(args: argparse.Namespace) -> int:
    from grainctl.config import load_settings
    from grainctl.serve import serve

    settings = load_settings(args.config)
    return serve(settings, host=args.host, port=args.port, config_path=args.config)


def _cmd_sim(args: argparse.Namespace) -> int:
    from grainctl.config import config_base, load_settings, parse_settings
    from grainctl.rig import build_world
    from grainctl.sim_link import default_control_path, run_sim

    if args.child:  # the settings come from the parent, on the first line of stdin
        settings = parse_settings(json.loads(sys.stdin.readline()), "<parent>")
        base = Path.cwd()
    else:
        settings = load_settings(args.config)
        base = config_base(args.config)
    control = args.control or default_control_path(settings.data_dir(base))
    return run_sim(
        settings,
        world=build_world(settings, streamed=True),
        control=control,
        print_config=args.print_config,
        config_out=args.config_out,
        child=args.child,
    )


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="grainctl", description=__doc__)
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("serve", help="run the daemon (simulated rig by default)")
    _add_config(p)
    p.add_argument("--host", default=None, help="bind address (default from config)")
    p.add_argument("--port", type=int, default=None, help="TCP port (default from config)")
    p.set_defaults(func=_cmd_serve)

    p = sub.add_parser(
        "sim",
        help="run the simulated rig as its own process, for `serve --config` of its config",
    )
    _add_config(p)
    p.add_argument(
        "--print-config",
        action="store_true",
        help="print the hardware-backend config that reaches it (then keep running)",
    )
    p.add_argument("--config-out", type=Path, default=None, help="write that config here")
    p.add_argument(
        "--control",
        type=Path,
        default=None,
        help="its control socket (default: <data dir>/sim.sock)",
    )
    p.add_argument("--child", action="store_true", help=argparse.SUPPRESS)  # the daemon's child
    p.set_defaults(func=_cmd_sim)

    p = sub.add_parser("check-config", help="validate a config file and print it resolved")
    _add_config(p)
    p.set_defaults(func=_cmd_check_config)

    p = sub.add_parser("config", help="the settings as a config file")
    config_sub = p.add_subparsers(dest="config_command", required=True)
    p = config_sub.add_parser(
        "dump", help="write every key of the settings (the defaults, or --config's) as TOML"
    )
    _add_config(p)
    p.add_argument("-o", "--output", type=Path, default=None, help="write here (default: stdout)")
    p.set_defaults(func=_cmd_config_dump)

    p = sub.add_parser("bench", help="run a benchmark and print one JSON object")
    p.add_argument("name", choices=BENCHES)
    p.add_argument("--json", action="store_true", help="compact single-line JSON")
    p.add_argument("--quick", action="store_true", help="fewer repetitions (smoke run)")
    p.add_argument(
        "options",
        nargs=argparse.REMAINDER,
        help="the benchmark's own options (see python -m bench.heldout --help)",
    )
    p.set_defaults(func=_cmd_bench)

    for name in PLUGINS:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as err:
            if err.name != name:
                raise
            continue
        module.register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )
    try:
        return int(args.func(args))
    except GrainctlError as err:
        print(f"grainctl: error: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
