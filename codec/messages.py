"""Wire messages: frozen dataclasses, msgpack encode, and a validating `Decoder`.

Every message is one msgpack map (one Zenoh sample or one UDP datagram) with the common keys
``"v"`` (schema version, int), ``"type"`` (message tag, str) and ``"seq"`` (uint64, per stream,
from 0), followed by the fields of its type. `encode` writes one canonical form (see
`wire_layout`): numbers at fixed byte offsets as float64 / uint64, strings last, so a fixed-layout
client (a Simulink Byte Pack block) can produce and read messages; floats survive the wire bit
for bit. `Decoder` accepts any valid msgpack encoding of the same map. Unknown keys are ignored
(forward compatibility: a later schema may add fields, always with defaults); an unknown ``v``
or ``type`` is rejected. Hot paths that need no message object use `encode_fields` and
`Decoder.decode_fields` (a tuple of field values in field order; same bytes, checks, errors).

Validation rules (the same in `encode` and `Decoder.decode`, so a peer never sends what its
partner rejects):

- numbers: int or float (never bool), finite, inside the field's range; ints are accepted where a
  float is expected and are returned as float;
- integers (``seq``, ``samples``): int (not bool, not float) in 0 .. 2**64-1;
- strings: printable ASCII, at most `MAX_STR_LEN` characters (``run_id`` and ``model`` not
  empty);
- payload: at most `MAX_PAYLOAD_BYTES` bytes.
"""

from __future__ import annotations

import math
import struct
from dataclasses import MISSING, dataclass, fields
from typing import Any, ClassVar

import msgpack

#: schema version written into every message as ``"v"``
SCHEMA_VERSION = 1
#: largest payload (msgpack bytes) accepted or produced: one UDP datagram, well under any MTU
MAX_PAYLOAD_BYTES = 1024
#: largest string field (characters)
MAX_STR_LEN = 128
UINT64_MAX = 2**64 - 1

#: SOC ranges (fractions). The true SOC of the plant and the stored SOC at power-up are physical
#: (0..1) with a margin for the model's integration overshoot at full/empty; an estimate may be
#: wrong but it must still reach the evaluator to be scored, so its range is wide and only
#: catches garbage.
SOC_TRUE_RANGE = (-0.05, 1.05)
SOC_ESTIMATE_RANGE = (-1.0, 2.0)
#: pack current, A (positive = discharge)
CURRENT_RANGE_A = (-10_000.0, 10_000.0)
VOLTAGE_RANGE_V = (0.0, 1_000.0)
TEMPERATURE_RANGE_C = (-273.15, 1_000.0)
#: time since the start of the run, s
TIME_RANGE_S = (0.0, 1e9)
#: estimator step time, µs (up to one hour: anything longer is garbage)
COMPUTE_RANGE_US = (0.0, 3.6e9)
SAMPLE_PERIOD_RANGE_S = (1e-6, 3600.0)
RUN_EVENTS = ("start", "end")
#: the level of a run's data: one measured cell or the 48 V pack
RUN_LEVELS = ("pack", "cell")


class DecodeError(ValueError):
    """A payload that is not a valid message; the text names the bad field and value."""


def _show(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 40 else text[:37] + "..."


# --- field checkers: each returns the normalised value or raises DecodeError --------------------


def _scalar(value: Any) -> Any:
    """A numpy scalar as its Python value (senders often hold numpy numbers); others unchanged."""
    if hasattr(value, "dtype") and hasattr(value, "item"):
        return value.item()
    return value


def _number(lo: float, hi: float):
    def check(name: str, value: Any) -> float:
        v = value if type(value) is float else _scalar(value)
        if isinstance(v, int | float) and not isinstance(v, bool):
            try:
                f = float(v)
            except OverflowError:  # an int beyond the float range: outside any range
                raise DecodeError(
                    f"bad `{name}`: {_show(value)} outside [{lo:g}, {hi:g}]"
                ) from None
            if math.isfinite(f):
                if lo <= f <= hi:
                    return f
                raise DecodeError(f"bad `{name}`: {_show(value)} outside [{lo:g}, {hi:g}]")
        raise DecodeError(f"bad `{name}`: expected a finite number, got {_show(value)}")

    return check


def _uint64(name: str, value: Any) -> int:
    v = value if type(value) is int else _scalar(value)
    if not isinstance(v, int) or isinstance(v, bool):
        raise DecodeError(f"bad `{name}`: expected an unsigned integer, got {_show(value)}")
    if not 0 <= v <= UINT64_MAX:
        raise DecodeError(f"bad `{name}`: {v} outside [0, 2**64-1]")
    return int(v)


def _string(min_len: int, choices: tuple[str, ...] | None = None):
    def check(name: str, value: Any) -> str:
        if type(value) is not str:
            raise DecodeError(f"bad `{name}`: expected a string, got {_show(value)}")
        if not min_len <= len(value) <= MAX_STR_LEN:
            raise DecodeError(
                f"bad `{name}`: length {len(value)} outside [{min_len}, {MAX_STR_LEN}]"
            )
        if not (value.isascii() and value.isprintable()):
            raise DecodeError(f"bad `{name}`: expected printable ASCII, got {_show(value)}")
        if choices is not None and value not in choices:
            raise DecodeError(f"bad `{name}`: expected one of {list(choices)}, got {_show(value)}")
        return value

    return check


#: each field's rule: float fields by range, string fields by (minimum length, choices); the
#: full checks (`_CHECKS`) and the generated hot paths (`_fast_rule`) are built from these
_FLOAT_RANGES = {
    "time_s": TIME_RANGE_S,
    "current_A": CURRENT_RANGE_A,
    "current_true_A": CURRENT_RANGE_A,
    "voltage_V": VOLTAGE_RANGE_V,
    "temperature_C": TEMPERATURE_RANGE_C,
    "compute_us": COMPUTE_RANGE_US,
    "sample_period_s": SAMPLE_PERIOD_RANGE_S,
    "initial_soc": SOC_TRUE_RANGE,
}
_STR_RULES = {
    "model": (1, None),
    "run_id": (1, None),
    "dataset": (0, None),
    "event": (1, RUN_EVENTS),
    "level": (1, RUN_LEVELS),
}

_CHECKS = {
    "seq": _uint64,
    "samples": _uint64,
    **{name: _number(*bounds) for name, bounds in _FLOAT_RANGES.items()},
    **{name: _string(*rule) for name, rule in _STR_RULES.items()},
}


# --- messages ----------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class Measurement:
    """plant → estimator: what the BMS measures at one sample."""

    TYPE: ClassVar[str] = "measurement"
    seq: int
    time_s: float
    current_A: float  # positive = discharge
    voltage_V: float  # pack terminal voltage
    temperature_C: float  # cell temperature


@dataclass(frozen=True, slots=True)
class Reference:
    """plant → evaluator only: the true SOC (never seen by the estimator)."""

    TYPE: ClassVar[str] = "reference"
    seq: int
    time_s: float
    soc: float  # fraction 0..1
    current_true_A: float  # current before sensor error, positive = discharge


@dataclass(frozen=True, slots=True)
class Estimate:
    """estimator → evaluator (and plant, for lockstep): the answer to measurement `seq`."""

    TYPE: ClassVar[str] = "estimate"
    seq: int  # seq of the measurement answered
    time_s: float  # time_s of that measurement
    soc: float  # fraction
    model: str  # artifact id, e.g. "layout2:3f2a9c1e"
    compute_us: float  # estimator step time, µs


@dataclass(frozen=True, slots=True)
class RunControl:
    """plant → all: start and end of a run."""

    TYPE: ClassVar[str] = "run"
    seq: int
    event: str  # "start" | "end"
    run_id: str
    dataset: str
    samples: int  # samples in the run (announced at start; sent at end)
    sample_period_s: float
    initial_soc: float  # the BMS's stored SOC at power-up: what the estimator starts from
    level: str = "pack"  # "pack" | "cell": what the run's currents and voltages are of


Message = Measurement | Reference | Estimate | RunControl
MESSAGE_TYPES: dict[str, type] = {
    cls.TYPE: cls for cls in (Measurement, Reference, Estimate, RunControl)
}
#: which message type each stream carries
STREAM_TYPES: dict[str, type] = {
    "measurement": Measurement,
    "reference": Reference,
    "estimate": Estimate,
    "run": RunControl,
}


def _soc_check(cls: type):
    lo, hi = SOC_ESTIMATE_RANGE if cls is Estimate else SOC_TRUE_RANGE
    return _number(lo, hi)


_MISSING = object()
#: per type: tuple of (field name, checker, default); a field added after schema version 1
#: has a default, which a message without it takes
_SCHEMAS: dict[type, tuple[tuple[str, Any, Any], ...]] = {
    cls: tuple(
        (
            f.name,
            _soc_check(cls) if f.name == "soc" else _CHECKS[f.name],
            _MISSING if f.default is MISSING else f.default,
        )
        for f in fields(cls)
    )
    for cls in MESSAGE_TYPES.values()
}


def _validate(cls: type, get, what: str) -> list[Any]:
    values = []
    for name, check, default in _SCHEMAS[cls]:
        try:
            raw = get(name)
        except KeyError:
            if default is _MISSING:
                raise DecodeError(f"missing field `{name}` in {what} message") from None
            raw = default
        values.append(check(name, raw))
    return values


_STR_FIELDS = frozenset({"model", "run_id", "dataset", "event", "level"})
_UINT_FIELDS = frozenset({"seq", "samples"})


def _fixstr(text: str) -> bytes:
    raw = text.encode("ascii")
    if len(raw) > 31:  # field names and type tags are static: caught at import
        raise ValueError(f"{text!r} is too long for a msgpack fixstr")
    return bytes([0xA0 | len(raw)]) + raw


def _fast_rule(name: str, cls: type) -> tuple[str, Any, Any, Any]:
    """(kind, lo, hi, choices) of a field for `_Layout.valid`: "f" float range, "u" uint64,
    "s" string length range and choices."""
    if name in _UINT_FIELDS:
        return ("u", 0, UINT64_MAX, None)
    if name in _STR_RULES:
        min_len, choices = _STR_RULES[name]
        return ("s", min_len, MAX_STR_LEN, choices)
    if name == "soc":
        return ("f", *(SOC_ESTIMATE_RANGE if cls is Estimate else SOC_TRUE_RANGE), None)
    return ("f", *_FLOAT_RANGES[name], None)


class _Layout:
    """The canonical wire form of one type: numbers first at fixed offsets, strings last."""

    def __init__(self, cls: type) -> None:
        names = [f.name for f in fields(cls)]
        self.numbers = [n for n in names if n not in _STR_FIELDS]
        self.strings = [n for n in names if n in _STR_FIELDS]
        self.order = self.numbers + self.strings  # wire order
        self.index = [names.index(n) for n in self.order]
        self.prefix = (
            bytes([0x80 | (2 + len(names))])
            + _fixstr("v")
            + bytes([SCHEMA_VERSION])
            + _fixstr("type")
            + _fixstr(cls.TYPE)
        )
        fmt, self.keys, offset, self.offsets = ">", [], len(self.prefix), {}
        for n in self.numbers:
            key = _fixstr(n) + (b"\xcf" if n in _UINT_FIELDS else b"\xcb")
            fmt += f"{len(key)}s" + ("Q" if n in _UINT_FIELDS else "d")
            self.keys.append(key)
            offset += len(key)
            self.offsets[n] = offset
            offset += 8
        self.fixed_size = offset
        self.struct = struct.Struct(fmt)
        self.string_keys = [_fixstr(n) + b"\xd9" for n in self.strings]
        self.names = tuple(names)
        self.encode_fast, self.decode_fast, self.encode_values, self.decode_values = _compile(
            self, cls, names
        )

    def pack(self, values: list[Any]) -> bytes:
        ordered = [values[i] for i in self.index]
        args: list[Any] = []
        for key, value in zip(self.keys, ordered, strict=False):
            args += (key, value)
        parts = [self.prefix, self.struct.pack(*args)]
        for key, value in zip(self.string_keys, ordered[len(self.numbers) :], strict=True):
            raw = value.encode("ascii")
            parts += (key, bytes([len(raw)]), raw)
        return b"".join(parts)


def _compile(lay: _Layout, cls: type, names: list[str]):
    """The hot paths of one type, generated once at import (as `dataclasses` does):

    - ``encode_fast(msg)``: the canonical bytes, or None when a value is not already in its
      normalised form and range (the full `_validate` then converts it or names it);
    - ``decode_fast(data)``: the message of a payload in exactly the canonical form with every
      value valid, else None (any other encoding, or a bad value, takes the full path);
    - ``encode_values(*values)`` / ``decode_values(data)``: the same on a tuple of the field
      values in field order, for hot paths that need no message object (`encode_fields`,
      `Decoder.decode_fields`).

    Both apply the rules of `_CHECKS` (see `_fast_rule`) with no per-field loop."""
    ns: dict[str, Any] = {
        "cls": cls,
        "S": lay.struct,
        "PREFIX": lay.prefix,
        "KEYS": tuple(lay.keys),
        "FIXED": lay.fixed_size,
        "P": len(lay.prefix),
    }
    var = {n: f"v{i}" for i, n in enumerate(names)}
    conds = []
    for i, n in enumerate(names):
        kind, lo, hi, choices = _fast_rule(n, cls)
        v = var[n]
        ns[f"lo{i}"], ns[f"hi{i}"], ns[f"ch{i}"] = lo, hi, choices
        if kind == "f":
            conds.append(f"type({v}) is float and lo{i} <= {v} <= hi{i}")
        elif kind == "u":
            conds.append(f"type({v}) is int and 0 <= {v} <= hi{i}")
        else:
            cond = f"type({v}) is str and lo{i} <= len({v}) <= hi{i} and {v}.isascii()"
            cond += f" and {v}.isprintable()" + (f" and {v} in ch{i}" if choices else "")
            conds.append(cond)
    for j, key in enumerate(lay.string_keys):
        ns[f"SK{j}"] = key
    all_ok = " and ".join(f"({c})" for c in conds)
    packed = ", ".join(f"KEYS[{j}], {var[n]}" for j, n in enumerate(lay.numbers))
    body = [f"    if not ({all_ok}):", "        return None"]
    parts = ["PREFIX", f"S.pack({packed})"]
    for j, n in enumerate(lay.strings):
        body.append(f"    r{j} = {var[n]}.encode('ascii')")
        parts += [f"SK{j}", f"bytes((len(r{j}),))", f"r{j}"]
    body.append(f"    return b''.join(({', '.join(parts)},))")
    enc = ["def encode_fast(msg):", *(f"    {var[n]} = msg.{n}" for n in names), *body]
    enc += ["", f"def encode_values({', '.join(var[n] for n in names)}):", *body]
    # decode: numbers come out of struct as float / int (uint64), so only ranges and strings
    # need checking
    dec = [
        "def decode_fast(data):",
        "    n = len(data)",
        "    if n < FIXED or data[:P] != PREFIX:",
        "        return None",
        "    t = S.unpack_from(data, P)",
        "    if t[0::2] != KEYS:",
        "        return None",
        f"    {', '.join(var[x] for x in lay.numbers)}, = t[1::2]",
        "    pos = FIXED",
    ]
    for j, n in enumerate(lay.strings):
        k = len(lay.string_keys[j])
        dec += [
            f"    if pos + {k} >= n or data[pos:pos + {k}] != SK{j}:",
            "        return None",
            f"    end = pos + {k + 1} + data[pos + {k}]",
            "    try:",
            f"        {var[n]} = bytes(data[pos + {k + 1}:end]).decode('ascii')",
            "    except UnicodeDecodeError:",
            "        return None",
            "    pos = end",
        ]
    dec += ["    if pos != n:", "        return None"]
    checks = [c for n, c in zip(names, conds, strict=True) if n not in _UINT_FIELDS]
    dec += [f"    if not ({' and '.join(f'({c})' for c in checks)}):", "        return None"]
    values = ", ".join(var[n] for n in names)
    dec_values = ["def decode_values(data):", *dec[1:], f"    return ({values},)"]
    dec.append(f"    return cls({values})")
    exec("\n".join([*enc, "", *dec, "", *dec_values]), ns)  # noqa: S102 - our own generated code
    return ns["encode_fast"], ns["decode_fast"], ns["encode_values"], ns["decode_values"]


_LAYOUTS: dict[type, _Layout] = {cls: _Layout(cls) for cls in MESSAGE_TYPES.values()}


def wire_layout(cls: type) -> list[tuple[str, int, str]]:
    """(field, byte offset of its value, wire type) of the canonical form `encode` writes:
    unsigned integers as msgpack uint64 (0xcf + 8 bytes big-endian), numbers as float64 (0xcb + 8
    bytes big-endian) at fixed offsets, then strings (str8: 0xd9, length byte, ASCII)."""
    lay = _LAYOUTS[cls]
    out = [(n, lay.offsets[n], "uint64" if n in _UINT_FIELDS else "float64") for n in lay.numbers]
    return out + [(n, -1, "str8") for n in lay.strings]


def encode(msg: Message) -> bytes:
    """Canonical msgpack bytes of `msg` (see `wire_layout`; any msgpack reader decodes them).

    Raises DecodeError (a ValueError) naming the field if a decoder would reject `msg`."""
    cls = type(msg)
    lay = _LAYOUTS.get(cls)
    if lay is None:
        raise TypeError(f"not a wire message: {_show(msg)}")
    data = lay.encode_fast(msg)
    if data is None:  # a value not already normalised: the full check converts or names it
        data = lay.pack(_validate(cls, lambda name: getattr(msg, name), cls.TYPE))
    if len(data) > MAX_PAYLOAD_BYTES:
        raise DecodeError(f"message of {len(data)} bytes exceeds {MAX_PAYLOAD_BYTES}")
    return data


def encode_fields(cls: type, *values: Any) -> bytes:
    """``encode(cls(*values))`` (`values` in field order) without building the message when the
    values are already in their normalised form: the same bytes, the same errors."""
    lay = _LAYOUTS.get(cls)
    if lay is None:
        raise TypeError(f"not a wire message type: {_show(cls)}")
    data = lay.encode_values(*values)
    return encode(cls(*values)) if data is None else data


def unpack_map(data: bytes | bytearray | memoryview) -> dict:
    """A payload as the msgpack map of a message of this schema version, with a ``type`` key
    (the rules every message shares, per-rig and batch); DecodeError otherwise."""
    try:
        obj = msgpack.unpackb(data, raw=False, strict_map_key=True)
    except Exception as exc:  # msgpack raises several types (ExtraData, FormatError, ...)
        detail = f"{type(exc).__name__}: {exc}".rstrip(": ")
        raise DecodeError(f"malformed msgpack ({detail})") from None
    if type(obj) is not dict:
        raise DecodeError(f"expected a msgpack map, got {type(obj).__name__}")
    for key in obj:  # strict_map_key still lets bin keys through
        if type(key) is not str:
            raise DecodeError(f"malformed msgpack (a map key of type {type(key).__name__})")
    if "v" not in obj:
        raise DecodeError("missing field `v` (schema version)")
    version = obj["v"]
    if type(version) is not int or version != SCHEMA_VERSION:
        raise DecodeError(
            f"unsupported schema version `v`={_show(version)} (supported: {SCHEMA_VERSION})"
        )
    if "type" not in obj:
        raise DecodeError("missing field `type`")
    return obj


def _check_size(data: bytes | bytearray | memoryview) -> None:
    if len(data) > MAX_PAYLOAD_BYTES:
        raise DecodeError(f"payload of {len(data)} bytes exceeds {MAX_PAYLOAD_BYTES}")


class Decoder:
    """Decodes and validates payloads of one stream. Build once per stream, reuse per message.

    ``Decoder(Measurement)`` accepts only measurements; ``Decoder()`` accepts every type.
    `decode` raises `DecodeError` (a ValueError) naming the bad field.
    """

    def __init__(self, *types: type) -> None:
        for t in types:
            if t not in _SCHEMAS:
                raise ValueError(f"not a wire message type: {_show(t)}")
        self._accepted = {t.TYPE: t for t in (types or MESSAGE_TYPES.values())}
        self._accepts_text = ", ".join(self._accepted)
        self._fast = [_LAYOUTS[t].decode_fast for t in self._accepted.values()]
        one = _LAYOUTS[types[0]] if len(types) == 1 else None
        self._values = one.decode_values if one else None
        self._names = one.names if one else ()

    def decode_fields(self, data: bytes | bytearray | memoryview) -> tuple:
        """``decode(data)``'s field values as a tuple in field order, without building the
        message on the hot path (a single-type decoder only); the same checks and errors."""
        if self._values is None:
            raise TypeError("decode_fields needs a decoder of one message type")
        _check_size(data)
        values = self._values(data)
        if values is not None:
            return values
        msg = self._decode_full(data)
        return tuple(getattr(msg, n) for n in self._names)

    @classmethod
    def for_stream(cls, stream: str) -> Decoder:
        """Decoder for the message type carried by `stream` (see `STREAM_TYPES`)."""
        try:
            return cls(STREAM_TYPES[stream])
        except KeyError:
            raise ValueError(
                f"unknown stream {stream!r}; expected one of {list(STREAM_TYPES)}"
            ) from None

    def decode(self, data: bytes | bytearray | memoryview) -> Message:
        _check_size(data)
        # the hot path: a payload in exactly the canonical form `encode` writes, read at its
        # fixed offsets; anything else (another encoder's map, or a bad value) takes the full path
        for decode_fast in self._fast:
            msg = decode_fast(data)
            if msg is not None:
                return msg
        return self._decode_full(data)

    def _decode_full(self, data: bytes | bytearray | memoryview) -> Message:
        """Any valid msgpack encoding of an accepted type, checked field by field."""
        obj = unpack_map(data)
        tag = obj["type"]
        cls = self._accepted.get(tag) if type(tag) is str else None
        if cls is None:
            if type(tag) is str and tag in MESSAGE_TYPES:
                raise DecodeError(
                    f"unexpected message type {tag!r} on this stream (accepts {self._accepts_text})"
                )
            raise DecodeError(f"unknown message type `type`={_show(tag)}")
        return cls(*_validate(cls, obj.__getitem__, tag))
