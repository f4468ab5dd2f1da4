"""`opa` console script: collects the COMMANDS of every package and dispatches."""
from __future__ import annotations

import argparse
import importlib
import sys
from collections import defaultdict
from typing import Iterable, List, Optional

from opa.cli.framework import Command, interrupt_handlers, interrupt_message, pending_interruption

# Packages whose `commands` module contributes sub-commands; missing ones are skipped.
COMMAND_MODULES = (
    "opa.cli.tasks",
    "opa.cli.perception",
    "opa.cli.policy",
    "opa.cli.checkpoints",
    "opa.cli.loop",
    "opa.cli.evaluation",
)


def _collect(modules: Iterable[str]) -> List[Command]:
    found: List[Command] = []
    for mod in modules:
        try:
            m = importlib.import_module(mod)
        except ModuleNotFoundError as exc:
            if exc.name == mod:  # the module itself does not exist (yet): nothing to add
                continue
            raise
        found.extend(getattr(m, "COMMANDS", []))
    return found


def build_parser(commands: Optional[List[Command]] = None) -> argparse.ArgumentParser:
    commands = _collect(COMMAND_MODULES) if commands is None else commands
    parser = argparse.ArgumentParser(prog="opa", description="Object Preference Adaptation on ManiSkill3")
    top = parser.add_subparsers(dest="group", metavar="COMMAND")
    top.required = True
    groups = defaultdict(list)
    for c in commands:
        groups[c.group].append(c)
    for group, cmds in sorted(groups.items()):
        if len(cmds) == 1 and cmds[0].name is None:
            p = top.add_parser(group, help=cmds[0].help, description=cmds[0].help)
            cmds[0].add_args(p)
            p.set_defaults(_run=cmds[0].run)
            continue
        gp = top.add_parser(group, help=" / ".join(c.name or "" for c in cmds))
        sub = gp.add_subparsers(dest=f"{group}_command", metavar="SUBCOMMAND")
        default = [c for c in cmds if c.default]
        if default:
            default[0].add_args(gp)
            gp.set_defaults(_run=default[0].run)
        else:
            sub.required = True
        for c in cmds:
            p = sub.add_parser(c.name, help=c.help, description=c.help)
            c.add_args(p)
            if c.default:
                # `opa viz --out Y policy`: the options before the sub-command were parsed by the group
                # parser; without this the sub-parser's defaults would silently overwrite them
                for action in p._actions:
                    if action.dest != "help":
                        action.default = argparse.SUPPRESS
            p.set_defaults(_run=c.run)
    return parser


def main(argv: Optional[List[str]] = None) -> int:
    args = build_parser().parse_args(argv)
    with interrupt_handlers():
        try:
            return int(args._run(args) or 0)
        except (ValueError, FileNotFoundError) as exc:
            intr = pending_interruption()  # a signal that surfaced inside compiled code as another error
            if intr is not None:
                print(interrupt_message(intr), file=sys.stderr)
                return intr.exit_code
            print(f"opa: error: {exc}", file=sys.stderr)
            return 2
        except KeyboardInterrupt as exc:  # the first SIGINT / SIGTERM: one line, no traceback
            print(interrupt_message(exc), file=sys.stderr)
            return getattr(exc, "exit_code", 130)


if __name__ == "__main__":
    sys.exit(main())
