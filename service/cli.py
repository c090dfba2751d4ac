"""The `bluevla` console script: one argparse tree, each subcommand registered by a light module.

Registration modules only build parsers; the heavy imports (torch, fastapi, highway-env) happen inside
the handler a subcommand runs, so `bluevla sim --help` does not load a model.
"""

from __future__ import annotations

import argparse
import importlib
import sys

# Each module's `register(subparsers)` adds its subcommand(s) and sets `func` on them.
COMMAND_MODULES = (
    "bluevla.service.serve_cli",  # serve
    "bluevla.models.toolkit.bench_cli",  # bench-model
    "bluevla.models.toolkit.gate_cli",  # gate import-blue | train | sensitivity | export | calibrate
    "bluevla.models.toolkit.analyze_cli",  # analyze results | impact
    "bluevla.models.toolkit.convert_cli",  # convert simlingo
    "bluevla.models.toolkit.drive_cli",  # train-backbone collect | train | reproduce | eval-text
    "bluevla.models.toolkit.loop_cli",  # loop
    "bluevla.clients.sim.cli",  # sim
    "bluevla.clients.loadtest.cli",  # loadtest
    "bluevla.clients.loadtest.soak_cli",  # soak
)
# The install extra each command needs (pyproject.toml); the base install is the client library alone.
EXTRA_OF = {"serve": "serve", "bench-model": "toolkit", "gate": "toolkit", "analyze": "toolkit", "convert": "toolkit",
            "train-backbone": "sim", "loop": "toolkit,sim", "sim": "sim", "loadtest": "loadtest",
            "soak": "loadtest"}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="bluevla", description="Gated VLA driving inference (BLUE method).")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as exc:
            if exc.name != name:  # a real missing dependency inside the module: say so
                raise
            continue  # that command group is not part of this build
        module.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if getattr(args, "func", None) is None:
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        return 130
    except ModuleNotFoundError as exc:
        if not exc.name or exc.name.split(".")[0] == "bluevla":
            raise
        extra = EXTRA_OF.get(args.command, "serve")
        print(f"bluevla {args.command}: error: {exc.name} is not installed; this command needs the '{extra}' "
              f"extra: pip install 'bluevla[{extra}]'", file=sys.stderr)
        return 2
    except (FileNotFoundError, ValueError) as exc:  # user errors: one line naming the file or flag
        print(f"bluevla {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
