"""The `soc-hil` command: one sub-command per module, imported only when used.

Each sub-command module exposes ``configure(parser)`` (adds its arguments) and ``run(args) -> int``.
Importing lazily keeps an estimator host free of torch and start-up fast. Arguments are checked
by their argparse types (``nodes.argtypes``); a sub-command reports any other mistake of the
user as a ``UserError`` (one line naming the value, exit 2). An ``OSError`` of one of the user's
paths (a path of the arguments, in or above it, or relative to the current folder: permission
denied, read-only file system, no such file, a folder where a file belongs, ...) is reported
alike (``<what>: <path>``). Every other exception is a bug and shows its traceback;
``SOC_HIL_DEBUG=1`` shows the traceback of user mistakes too.
"""

from __future__ import annotations

import argparse
import errno
import importlib
import logging
import os
import re
import sys
from pathlib import Path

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
            p.set_defaults(_run=mod.run, _parser=p)
    return parser


#: a value that starts with "-" and a digit or ".", which argparse takes for a number only in
#: the forms -5 and -.5 / -5.5 (so -5x, -1e3 would be taken for an option)
_DASH_VALUE = re.compile(r"-\.?\d")
_ARGPARSE_NUMBER = re.compile(r"^-\d+$|^-\d*\.\d+$")


def join_dash_values(argv: list[str]) -> list[str]:
    """``argv`` with ``--opt -5x`` written as ``--opt=-5x``, so argparse hands a value like
    -5x or -1e3 to the option's type (which names it) instead of reporting "expected one
    argument"; values argparse reads as numbers, and everything after ``--``, stay as they are."""
    out: list[str] = []
    k = 0
    while k < len(argv):
        a = argv[k]
        if a == "--":
            out.extend(argv[k:])
            break
        nxt = argv[k + 1] if k + 1 < len(argv) else None
        if (
            a.startswith("--")
            and "=" not in a
            and nxt is not None
            and _DASH_VALUE.match(nxt)
            and not _ARGPARSE_NUMBER.match(nxt)
        ):
            out.append(f"{a}={nxt}")
            k += 2
            continue
        out.append(a)
        k += 1
    return out


#: errno values of a path the user gave that cannot be used as asked
_PATH_ERRNOS = {
    errno.EACCES,
    errno.EPERM,
    errno.EEXIST,
    errno.EISDIR,
    errno.ENOTDIR,
    errno.ENOENT,
    errno.EROFS,
    errno.ENAMETOOLONG,
}


def _arg_paths(args: argparse.Namespace) -> list[Path]:
    """The absolute paths of the argument values that are text or paths."""
    out = []
    for key, value in vars(args).items():
        if key.startswith("_"):
            continue
        for v in value if isinstance(value, list | tuple) else [value]:
            if isinstance(v, str | os.PathLike) and str(v):
                out.append(Path(os.path.abspath(v)))
    return out


def user_path_error(exc: OSError, args: argparse.Namespace) -> str | None:
    """``<what>: <path>`` if ``exc`` is about one of the user's paths (relative to the current
    folder, or a path of the arguments, in or above it), else None (a bug)."""
    if exc.errno not in _PATH_ERRNOS or exc.filename is None:
        return None
    name = os.fsdecode(exc.filename) if isinstance(exc.filename, bytes | str) else None
    if not name:
        return None
    if os.path.isabs(name):
        path = Path(os.path.abspath(name))
        given = _arg_paths(args)
        if not any(path == g or g in path.parents or path in g.parents for g in given):
            return None
    what = exc.strerror or type(exc).__name__
    return f"{what}: {name}"


def main(argv: list[str] | None = None) -> int:
    try:
        return _main(argv)
    except KeyboardInterrupt:  # Ctrl-C before a command's own handling (e.g. while importing)
        print("soc-hil: interrupted", file=sys.stderr)
        return 130


def _main(argv: list[str] | None) -> int:
    argv = join_dash_values(sys.argv[1:] if argv is None else list(argv))
    parser = build_parser(argv)
    try:
        args, extra = parser.parse_known_args(argv)
        if extra:
            # named by the sub-command's parser when they follow the sub-command
            sub = getattr(args, "_parser", None)
            command = getattr(args, "command", None)
            at = argv.index(command) if command in argv else len(argv)
            after = all(k > at for k, a in enumerate(argv) if a in extra)
            (sub if sub is not None and after else parser).error(
                f"unrecognized arguments: {' '.join(extra)}"
            )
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
    except OSError as exc:  # a path of the user's that cannot be read or written
        message = user_path_error(exc, args)
        if message is None or os.environ.get("SOC_HIL_DEBUG"):
            raise
        print(f"soc-hil {args.command}: error: {message}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
