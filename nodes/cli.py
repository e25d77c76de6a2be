"""The `soc-hil` command: one sub-command per module, imported only when used.

Each sub-command module exposes ``configure(parser)`` (adds its arguments) and ``run(args) -> int``.
Importing lazily keeps an estimator host free of torch and start-up fast. Arguments are checked
by their argparse types (``nodes.argtypes``); a sub-command reports any other mistake of the
user as a ``UserError`` (one line naming the value, exit 2). Every other exception is a bug
and shows its traceback.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import os
import sys

from nodes.errors import UserError

#: sub-command -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "datasets": ("nodes.plant.cli", "generate the training and test datasets (10 Hz CSV)"),
    "train": ("training.cli", "train a NARX estimator with Levenberg-Marquardt"),
    "evaluate": ("nodes.evaluator.cli", "run an estimator offline over a dataset, print metrics"),
    "plant": ("nodes.plant.peer", "run the plant peer (pack model or dataset replay)"),
    "validate-plant": (
        "nodes.plant.validate",
        "drive the plant with a measured file's current, compare voltage and temperature",
    ),
    "estimator": ("nodes.estimator.peer", "run the estimator peer"),
    "evaluator": ("nodes.evaluator.peer", "run the evaluator peer (metrics, recordings)"),
    "demo": ("nodes.demo", "the paper's HIL experiment: 3 peers, 2 layouts, 2 datasets"),
    "bench": ("nodes.bench", "measure round-trip latency and lockstep throughput"),
    "fleet": ("nodes.fleet", "play N packs (rigs) from one process against an estimator service"),
    "report": ("nodes.evaluator.report", "regenerate report.md and figures of a run"),
    "view": ("nodes.evaluator.view", "open a run's recordings in the rerun viewer"),
    "export": (
        "nodes.evaluator.export",
        "write a run's recordings as MDF4 (asammdf), CSV or Parquet files",
    ),
    "certs": ("nodes.transport.certs", "write a CA and one certificate per role (mutual TLS)"),
    "router": ("nodes.transport.router", "run a Zenoh router (mutual TLS, access control by role)"),
    "relay": ("nodes.relay", "an impairing UDP relay (drop, duplicate, reorder, delay; seeded)"),
    "export-c": ("nodes.estimator.export_c", "generate C99 of an estimator, build and measure it"),
}


def build_parser(argv: list[str]) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="soc-hil",
        description="Hardware-in-the-loop rig for battery state-of-charge estimation. "
        "Positive current = discharge throughout.",
    )
    parser.add_argument(
        "-v", "--verbose", action="count", default=0, help="more logging (-vv: debug)"
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    # Only the chosen sub-command's module is imported; the others get a bare entry for --help.
    chosen = next((a for a in argv if not a.startswith("-")), None)
    for name, (module, help_text) in COMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        if name == chosen:
            mod = importlib.import_module(module)
            p.description = (mod.__doc__ or help_text).strip()
            p.formatter_class = argparse.RawDescriptionHelpFormatter
            mod.configure(p)
            p.set_defaults(_run=mod.run)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    parser = build_parser(argv)
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # --help, or a bad argument that argparse already named
        return exc.code if isinstance(exc.code, int) else 2
    logging.basicConfig(
        level=[logging.WARNING, logging.INFO, logging.DEBUG][min(args.verbose, 2)],
        format="%(asctime)s %(name)s %(levelname)s %(message)s",
    )
    if not getattr(args, "_run", None):
        parser.print_help()
        return 2
    try:
        return int(args._run(args) or 0)
    except UserError as exc:  # a mistake of the user: one line, no traceback
        if os.environ.get("SOC_HIL_DEBUG"):
            raise
        print(f"soc-hil {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
