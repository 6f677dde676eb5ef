"""`companion` console script: one subcommand per module in companion.commands.

Each command module defines `HELP` (one line), `add_arguments(parser)` and
`main(args) -> int` (the exit status). Modules are imported only when needed, so a
broken optional dependency of one command does not break the others.
"""
from __future__ import annotations

import argparse
import importlib
import sys

COMMANDS = {
    "demo": "companion.commands.demo",      # bundled simulated autopilot flies a sample mission
    "run": "companion.commands.run",        # the companion on a real (or simulated) vehicle
    "plan": "companion.commands.plan",      # plan a mission file offline
    "replay": "companion.commands.replay",  # replay a logged flight
}


def build_parser(argv: list[str]) -> tuple[argparse.ArgumentParser, object | None]:
    parser = argparse.ArgumentParser(prog="companion", description="Quadrotor companion computer: "
                                     "mission download, learned-allocation minimum-snap planning, offboard/guided flight, replay.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    chosen = argv[0] if argv and argv[0] in COMMANDS else None
    module = None
    for name, modname in COMMANDS.items():
        if name == chosen:
            module = importlib.import_module(modname)
            p = sub.add_parser(name, help=module.HELP, description=module.HELP)
            module.add_arguments(p)
        else:
            sub.add_parser(name, help=f"see 'companion {name} --help'")
    return parser, module


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser, module = build_parser(argv)
    args = parser.parse_args(argv)
    if module is None:
        parser.print_help()
        return 2
    try:
        return int(module.main(args) or 0)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
