"""Key expressions of the rig: ``soc-hil/<rig>/<publisher role>/<stream>`` and liveliness tokens
``soc-hil/<rig>/alive/<role>``."""

from __future__ import annotations

import re

ROOT = "soc-hil"
DEFAULT_RIG = "default"
#: stream name -> key suffix below ``soc-hil/<rig>/`` (the prefix is the publishing role)
STREAM_PATHS: dict[str, str] = {
    "measurement": "plant/measurement",
    "reference": "plant/reference",
    "run": "plant/run",
    "estimate": "estimator/estimate",
}
STREAMS: tuple[str, ...] = tuple(STREAM_PATHS)
ROLES: tuple[str, ...] = ("plant", "estimator", "evaluator")
#: batch streams of a gateway ``soc-hil/<gateway>/<path>`` (docs/fleet.md), by message type
BATCH_PATHS: dict[str, str] = {
    "measurement_batch": "gateway/batch",
    "estimate_batch": "estimator/batch",
}

# One key chunk: no '/', no wildcards or Zenoh-reserved characters ('*', '$', '?', '#'), no spaces.
_CHUNK = RIG_CHUNK = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.\-]{0,63}")


def validate_rig(rig: str) -> str:
    """`rig` unchanged if it is a valid single key chunk, else ValueError naming it."""
    if not isinstance(rig, str) or not _CHUNK.fullmatch(rig):
        raise ValueError(
            f"bad rig name {rig!r}: use 1-64 characters from A-Z a-z 0-9 _ . - "
            "(not starting with . or -)"
        )
    return rig


# A rig pattern: rig-name characters and '*' (any run of characters within the name).
_PATTERN = re.compile(r"[A-Za-z0-9_.\-*]{1,64}")


def is_rig_pattern(text: str) -> bool:
    return isinstance(text, str) and "*" in text


def validate_rig_or_pattern(text: str) -> str:
    """`text` if it is a rig name or a rig pattern (``*``, ``fleet-*``, ``lab*-a``), else
    ValueError naming it."""
    if is_rig_pattern(text):
        if not _PATTERN.fullmatch(text) or "**" in text:
            raise ValueError(
                f"bad rig pattern {text!r}: use rig-name characters and '*' (any characters "
                "within one rig name), e.g. '*' or 'fleet-*'"
            )
        return text
    return validate_rig(text)


def chunk_pattern(pattern: str) -> str:
    """The Zenoh key chunk of a rig pattern: ``*`` alone, else each ``*`` as Zenoh's
    within-chunk wildcard ``$*`` (``fleet-*`` -> ``fleet-$*``)."""
    validate_rig_or_pattern(pattern)
    return pattern if pattern == "*" else pattern.replace("*", "$*")


def pattern_key(pattern: str, path: str) -> str:
    """``soc-hil/<pattern chunk>/<path>``: every rig's (or gateway's) key below `path`."""
    return f"{ROOT}/{chunk_pattern(pattern)}/{path}"


def rig_of_key(key_expr: str) -> str:
    """The rig (or gateway) chunk of a key ``soc-hil/<rig>/...``."""
    return key_expr.split("/", 2)[1]


def key(rig: str, stream: str) -> str:
    """Key expression of `stream` on `rig`, e.g. ``soc-hil/default/plant/measurement``."""
    try:
        path = STREAM_PATHS[stream]
    except KeyError:
        raise ValueError(f"unknown stream {stream!r}; expected one of {list(STREAMS)}") from None
    return f"{ROOT}/{validate_rig(rig)}/{path}"


def batch_key(gateway: str, kind: str) -> str:
    """Key of a gateway's batch stream, e.g. ``soc-hil/lab/gateway/batch``."""
    try:
        path = BATCH_PATHS[kind]
    except KeyError:
        raise ValueError(
            f"unknown batch kind {kind!r}; expected one of {list(BATCH_PATHS)}"
        ) from None
    return f"{ROOT}/{validate_rig(gateway)}/{path}"


def liveliness_key(rig: str, role: str) -> str:
    """Liveliness token key of `role` on `rig`, e.g. ``soc-hil/default/alive/plant``.

    `role` is normally one of `ROLES`; any valid chunk is accepted (e.g. ``bench``). A rig
    pattern gives one token for every matching rig (a fleet estimator's).
    """
    if not isinstance(role, str) or not _CHUNK.fullmatch(role):
        raise ValueError(f"bad role name {role!r}: use 1-64 characters from A-Z a-z 0-9 _ . -")
    if is_rig_pattern(rig):
        return pattern_key(rig, f"alive/{role}")
    return f"{ROOT}/{validate_rig(rig)}/alive/{role}"


def alive_prefix(rig: str) -> str:
    """Key expression matching every liveliness token of `rig`."""
    return f"{ROOT}/{validate_rig(rig)}/alive/*"
