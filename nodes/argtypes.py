"""argparse value types: the one way the command line validates its arguments.

Each returns the parsed value or raises ``argparse.ArgumentTypeError`` with a message naming
the bad value, which argparse prints as ``soc-hil CMD: error: argument --X: ...`` (exit 2).
"""

from __future__ import annotations

import argparse
import math
import os
from collections.abc import Callable
from pathlib import Path

__all__ = [
    "ABSOLUTE_ZERO_C",
    "existing_file",
    "finite_float",
    "fraction",
    "int_at_least",
    "pace",
    "port",
    "positive_float",
    "temperature_C",
]

#: absolute zero [°C]
ABSOLUTE_ZERO_C = -273.15


def _number(text: str, kind: type) -> float | int:
    try:
        value = kind(text)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"{text!r} is not {'an integer' if kind is int else 'a number'}"
        ) from None
    if kind is float and not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"{text!r} is not a finite number")
    return value


def finite_float(text: str) -> float:
    """Any finite number."""
    return float(_number(text, float))


def positive_float(text: str) -> float:
    """A finite number > 0."""
    value = _number(text, float)
    if value <= 0:
        raise argparse.ArgumentTypeError(f"{text!r} must be > 0")
    return value


def non_negative_float(text: str) -> float:
    """A finite number >= 0."""
    value = _number(text, float)
    if value < 0:
        raise argparse.ArgumentTypeError(f"{text!r} must be >= 0")
    return value


def fraction(text: str) -> float:
    """A number in 0..1 (an SOC)."""
    value = _number(text, float)
    if not 0.0 <= value <= 1.0:
        raise argparse.ArgumentTypeError(f"{text!r} must be in 0..1")
    return value


def open_fraction(text: str) -> float:
    """A number strictly between 0 and 1 (an error band)."""
    value = _number(text, float)
    if not 0.0 < value < 1.0:
        raise argparse.ArgumentTypeError(f"{text!r} must be between 0 and 1 (exclusive)")
    return value


def int_at_least(low: int) -> Callable[[str], int]:
    """An integer ≥ ``low``."""

    def parse(text: str) -> int:
        value = _number(text, int)
        if value < low:
            raise argparse.ArgumentTypeError(f"{text!r} must be >= {low}")
        return value

    parse.__name__ = f"int>={low}"
    return parse


def temperature_C(text: str) -> float:
    """A finite temperature [°C] above absolute zero."""
    value = _number(text, float)
    if value <= ABSOLUTE_ZERO_C:
        raise argparse.ArgumentTypeError(
            f"{text!r} is not above absolute zero ({ABSOLUTE_ZERO_C:g} °C)"
        )
    return value


def ip_address(text: str) -> str:
    """A numeric IPv4 or IPv6 address (what a server binds to)."""
    import ipaddress

    try:
        return str(ipaddress.ip_address(text))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an IP address") from None


def port(text: str) -> int:
    """A TCP/UDP port number, 1..65535."""
    value = _number(text, int)
    if not 1 <= value <= 65535:
        raise argparse.ArgumentTypeError(f"{text!r} is not a port number (1..65535)")
    return value


def existing_file(text: str) -> Path:
    """The path of a readable file that exists (not a folder)."""
    path = Path(text)
    try:
        is_dir = path.is_dir()
        is_file = path.is_file()
    except OSError as exc:  # e.g. a name too long
        raise argparse.ArgumentTypeError(f"{text!r}: {exc.strerror or exc}") from None
    if is_dir:
        raise argparse.ArgumentTypeError(f"{text!r} is a folder, not a file")
    if not is_file:
        if path.exists():
            raise argparse.ArgumentTypeError(f"{text!r} is not a regular file")
        parent = path.parent
        if parent.is_dir() and not os.access(parent, os.X_OK):
            raise argparse.ArgumentTypeError(
                f"{text!r}: permission denied (folder {str(parent)!r})"
            )
        raise argparse.ArgumentTypeError(f"{text!r}: no such file")
    try:
        with path.open("rb"):
            pass
    except OSError as exc:
        raise argparse.ArgumentTypeError(
            f"{text!r}: cannot be read: {(exc.strerror or str(exc)).lower()}"
        ) from None
    return path


def pace(text: str):
    """A ``nodes.runtime.Pace``: realtime, lockstep or Nx."""
    from nodes.runtime import Pace

    try:
        return Pace.parse(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc).removeprefix("bad pace ")) from None
