"""The ``progvalve`` command line: one subcommand per step of the workflow.

:func:`build_parser` gathers the commands of the modules of this package (``run``,
``experiment`` and ``flowmap``; ``calibrate`` and ``validate``; ``tune`` and ``export``;
``excitation`` and ``practice``) and those registered under the entry-point group
:data:`PLUGIN_GROUP` (the service registers ``serve`` there, so this library never imports
it). Every command's help has examples; the exit codes and ``--url`` are those of
:mod:`progvalve.cli._common` (docs/cli.md).
"""

from __future__ import annotations

import argparse
import sys
from typing import Any

from progvalve import __version__
from progvalve.cli import calibrate, plan, sim, tune

DESCRIPTION = """\
Calibrate and tune programmable valves on an electro-hydraulic boom, from the shell.

The workflow on a machine: write the excitation plan, run it and log the machine, calibrate
the valves from the log, validate the model on another log, tune the gains, and export the
parameter set for the controller. Without a machine, practice makes the log on the simulated
rig. Every command works here, or through a running service with --url (or PROGVALVE_URL).

Exit codes: 0 done, 2 bad input (the message names the file, line and column, or the field),
1 failed. "progvalve COMMAND --help" shows a command's options and examples."""

EPILOG = """\
examples:
  progvalve practice --out rig.csv                        # a log of the simulated rig
  progvalve calibrate rig.csv --out cal                   # valves, plant, report, controller.h
  progvalve practice --seed 2 --out fresh.csv             # the same machine, other noise
  progvalve validate fresh.csv --calibration cal --out val
  progvalve export --calibration cal --out deploy"""

PLUGIN_GROUP = "progvalve.cli"
"""Entry-point group of further subcommands: each entry is called with the subparsers."""


class _TopFormatter(argparse.RawDescriptionHelpFormatter):
    """The top-level help: every command's name and help on one line."""

    def __init__(self, prog: str) -> None:
        super().__init__(prog, max_help_position=24, width=100)

    def add_argument(self, action: argparse.Action) -> None:
        super().add_argument(action)
        self._action_max_length = max(self._action_max_length, 18)  # "    experiment" and 4


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="progvalve",
        description=DESCRIPTION,
        epilog=EPILOG,
        formatter_class=_TopFormatter,
    )
    p.add_argument("--version", action="version", version=f"progvalve {__version__}")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND", title="commands")
    plan.add_commands(sub)
    calibrate.add_commands(sub)
    tune.add_commands(sub)
    sim.add_commands(sub)
    _add_plugin_commands(sub)
    return p


def _add_plugin_commands(sub: Any) -> None:
    from importlib.metadata import entry_points

    for ep in sorted(entry_points(group=PLUGIN_GROUP), key=lambda e: e.name):
        try:
            add = ep.load()
        except ImportError as exc:  # a plugin whose own package is missing
            print(f"warning: command '{ep.name}' unavailable: {exc}", file=sys.stderr)
            continue
        add(sub)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return int(args.func(args))


__all__ = ["PLUGIN_GROUP", "build_parser", "main"]
