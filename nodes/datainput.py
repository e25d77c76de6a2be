"""The one way a command reads a data file: format, sign, level and current-sensor flags.

``add_data_args`` adds the flags; ``read_data`` applies them in a fixed order: read (format from
the header, see ``nodes.dataset``), check the reference, move to ``--scale-to`` (I/Q rule), check
the level against what the command runs at, then add the current-sensor error to what the
estimator sees (never to the reference).
"""

from __future__ import annotations

import argparse
import logging

from nodes.argtypes import finite_float, positive_float
from nodes.dataset import (
    CELL_CAPACITY_AH,
    CURRENT_SIGNS,
    Dataset,
    load_csv,
    require_level,
    require_reference,
    to_level,
    with_current_error,
)
from nodes.errors import UserError

log = logging.getLogger(__name__)

__all__ = ["add_data_args", "check_data_flags", "os_error_text", "read_data", "warn_coverage"]


class _GivenAction(argparse.Action):
    """Stores the value and records that the flag was given (``args._given_<dest>``), for a flag
    whose default is a value (so that one that only applies with another flag can be refused)."""

    def __call__(self, parser, namespace, values, option_string=None):
        setattr(namespace, self.dest, values)
        setattr(namespace, f"_given_{self.dest}", option_string)


def add_data_args(parser: argparse.ArgumentParser, sensor: bool = True, scale: bool = True) -> None:
    """The data-file flags; ``sensor``: also the current-sensor error flags; ``scale``: also
    --scale-to and --cell-capacity-Ah."""
    parser.add_argument(
        "--current-sign",
        choices=CURRENT_SIGNS,
        default=None,
        help="generic measured CSV only: the sign its current gives a discharge "
        "(default discharge-positive)",
    )
    if scale:
        parser.add_argument(
            "--scale-to",
            choices=("cell", "pack"),
            default=None,
            metavar="LEVEL",
            help="run the file at LEVEL (cell | pack) by the I/Q rule: pack current = cell "
            "current x 25 Ah / cell capacity, pack voltage = 14 x cell voltage",
        )
        parser.add_argument(
            "--cell-capacity-Ah",
            type=positive_float,
            default=CELL_CAPACITY_AH,
            action=_GivenAction,
            metavar="Q",
            help=f"cell capacity of --scale-to [Ah] (default {CELL_CAPACITY_AH:g}, the LG "
            "18650HG2's C/20 capacity at 25 degC)",
        )
    if sensor:
        parser.add_argument(
            "--current-offset-A",
            type=finite_float,
            default=0.0,
            metavar="X",
            help="current-sensor offset added to what the estimator sees [A] (positive = more "
            "discharge read than flowed; the reference is untouched)",
        )
        parser.add_argument(
            "--current-gain",
            type=positive_float,
            default=1.0,
            metavar="G",
            help="current-sensor gain: the estimator sees G x current (1.01 = +1 %%)",
        )


def read_data(
    args: argparse.Namespace,
    what: str,
    level: str | None = None,
    path=None,
    flag: str = "--data",
    reference: bool = True,
) -> Dataset:
    """The data file of ``args.data`` (or ``path``) with the flags of :func:`add_data_args`
    applied; ``level``: the level ``what`` runs at (None: any); ``reference``: the file must
    hold a reference SOC. ``UserError`` naming ``flag`` and the problem."""
    check_data_flags(args)
    path = args.data if path is None else path
    try:
        ds = load_csv(path, args.current_sign)
        if reference:
            ds = require_reference(ds, what)
        if getattr(args, "scale_to", None) is not None:
            ds = to_level(ds, args.scale_to, args.cell_capacity_Ah)
        if level is not None:
            ds = require_level(ds, level, what)
        ds = with_current_error(
            ds, getattr(args, "current_offset_A", 0.0), getattr(args, "current_gain", 1.0)
        )
    except ValueError as exc:
        raise UserError(f"bad {flag}: {exc}") from None
    except OSError as exc:  # missing, unreadable, a folder, ...
        raise UserError(f"bad {flag}: {os_error_text(exc)}") from None
    return ds


def check_data_flags(args: argparse.Namespace) -> None:
    """``UserError`` for a flag of :func:`add_data_args` that the others make pointless:
    --cell-capacity-Ah without --scale-to."""
    given = getattr(args, "_given_cell_capacity_Ah", None)
    if given and getattr(args, "scale_to", None) is None:
        raise UserError(
            f"{given} {args.cell_capacity_Ah:g} applies to --scale-to only (the cell capacity "
            "by which a file is moved to another level)"
        )


def os_error_text(exc: OSError) -> str:
    """``<what>: <path>`` of an ``OSError`` (its own message if it names no file)."""
    if exc.strerror and exc.filename is not None:
        return f"{exc.strerror}: {exc.filename}"
    return str(exc)


def warn_coverage(est, ds) -> None:
    """Log what of `ds` lies outside what NARX estimator `est` was trained on (a warning, not an
    error: the run is still a valid test, of extrapolation)."""
    model = getattr(est, "model", None)
    if model is None:
        return
    from nodes.dataset import sample_dt_s
    from nodes.estimator.narx import input_coverage

    for line in input_coverage(
        model, ds.current_A, ds.voltage_V, ds.temperature_C, sample_dt_s(ds.time_s)
    ):
        why = "" if line.startswith("sample period") else ": its estimates there extrapolate"
        log.warning("%s on %s: %s%s", est.model_id, ds.name, line, why)
