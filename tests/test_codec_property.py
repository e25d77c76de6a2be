"""Property-based tests of the wire codec (hypothesis, derandomized: the same examples every run).

(a) any bytes in -> a message or `DecodeError`, for every decoder, and a decoded message
    re-encodes to itself; (b) valid messages of every type round-trip bit for bit; (c) `encode`
    rejects exactly the field values `Decoder.decode` rejects, with the same message.
"""

from __future__ import annotations

import dataclasses
import math
import struct

import msgpack
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from codec import MAX_PAYLOAD_BYTES, DecodeError, Decoder, encode
from codec.messages import (
    COMPUTE_RANGE_US,
    CURRENT_RANGE_A,
    MAX_STR_LEN,
    MESSAGE_TYPES,
    RUN_EVENTS,
    RUN_LEVELS,
    SAMPLE_PERIOD_RANGE_S,
    SOC_ESTIMATE_RANGE,
    SOC_TRUE_RANGE,
    STREAM_TYPES,
    TEMPERATURE_RANGE_C,
    TIME_RANGE_S,
    UINT64_MAX,
    VOLTAGE_RANGE_V,
    Estimate,
    Measurement,
    wire_layout,
)

pytestmark = pytest.mark.timeout(120)

#: deterministic, no example database, no per-example deadline (a loaded CI machine is slow)
_BASE = settings(
    derandomize=True,
    database=None,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)


def prop(max_examples: int) -> settings:
    """The settings of every property here, with `max_examples` examples."""
    return settings(_BASE, max_examples=max_examples)


TYPES = list(MESSAGE_TYPES.values())
DECODERS = [("any", Decoder(), tuple(TYPES))] + [
    (stream, Decoder.for_stream(stream), (cls,)) for stream, cls in STREAM_TYPES.items()
]
INT64_MIN = -(2**63)

# --- strategies of valid field values ----------------------------------------------------------

#: printable ASCII, the only characters a wire string may hold
ASCII = st.characters(min_codepoint=0x20, max_codepoint=0x7E)


def _numbers(lo: float, hi: float) -> st.SearchStrategy:
    """Finite numbers in [lo, hi]: floats (edges and -0.0 included) and ints."""
    return st.one_of(
        st.floats(lo, hi, allow_nan=False, allow_infinity=False),
        st.sampled_from([lo, hi]),
        st.integers(math.ceil(lo), math.floor(hi)),
    )


_NUMBER_RANGES = {
    "time_s": TIME_RANGE_S,
    "current_A": CURRENT_RANGE_A,
    "current_true_A": CURRENT_RANGE_A,
    "voltage_V": VOLTAGE_RANGE_V,
    "temperature_C": TEMPERATURE_RANGE_C,
    "compute_us": COMPUTE_RANGE_US,
    "sample_period_s": SAMPLE_PERIOD_RANGE_S,
    "initial_soc": SOC_TRUE_RANGE,
}
_STRINGS = {"model": 1, "run_id": 1, "dataset": 0}  # name -> minimum length
_CHOICES = {"event": RUN_EVENTS, "level": RUN_LEVELS}
_UINTS = ("seq", "samples")


def field_range(cls: type, name: str) -> tuple[float, float] | None:
    """The numeric range of a number field of `cls` (None for other fields)."""
    if name == "soc":
        return SOC_ESTIMATE_RANGE if cls is Estimate else SOC_TRUE_RANGE
    return _NUMBER_RANGES.get(name)


def valid_value(cls: type, name: str) -> st.SearchStrategy:
    """Every value the codec accepts for field `name` of `cls`."""
    if name in _UINTS:
        return st.one_of(st.integers(0, UINT64_MAX), st.sampled_from([0, UINT64_MAX]))
    if name in _STRINGS:
        return st.text(ASCII, min_size=_STRINGS[name], max_size=MAX_STR_LEN)
    if name in _CHOICES:
        return st.sampled_from(_CHOICES[name])
    return _numbers(*field_range(cls, name))


def fields_of(cls: type) -> list[str]:
    return [f.name for f in dataclasses.fields(cls)]


@st.composite
def messages(draw, cls: type | None = None):
    """A valid message of `cls` (any type when None)."""
    cls = cls or draw(st.sampled_from(TYPES))
    return cls(**{n: draw(valid_value(cls, n)) for n in fields_of(cls)})


#: msgpack-able Python objects: what a foreign writer can put on the wire
SCALARS = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(INT64_MIN, UINT64_MAX),
    st.floats(),  # nan, inf and -0.0 included
    st.text(max_size=40),
    st.text(ASCII, max_size=MAX_STR_LEN + 2),
    st.binary(max_size=40),
)
OBJECTS = st.recursive(
    SCALARS,
    lambda inner: st.one_of(
        st.lists(inner, max_size=5),
        st.dictionaries(st.one_of(st.text(max_size=10), st.binary(max_size=4)), inner, max_size=5),
    ),
    max_leaves=15,
)
#: field values just outside, on or far from the valid ones
EDGES = st.sampled_from(
    [
        math.nan,
        math.inf,
        -math.inf,
        -0.0,
        -1,
        -1e-300,
        UINT64_MAX,
        INT64_MIN,
        1e308,
        True,
        False,
        None,
        "",
        "x" * (MAX_STR_LEN + 1),
        "a\nb",
        "\x7f",
        "start",
        "end",
        "pack",
        "cell",
        b"m",
        [],
        {},
    ]
)


@st.composite
def message_like_maps(draw) -> dict:
    """A message as a plain map (keys in any order, unknown keys added) with 0-3 of its keys
    (``v``, ``type``, fields) removed or set to a random, edge or other field's value."""
    msg = draw(messages())
    cls = type(msg)
    obj: dict = {"v": 1, "type": cls.TYPE} | {n: getattr(msg, n) for n in fields_of(cls)}
    for _ in range(draw(st.integers(0, 3))):
        name = draw(st.sampled_from(list(obj)))
        action = draw(st.sampled_from(["delete", "random", "edge", "edge", "other"]))
        if action == "delete":
            del obj[name]
        elif action == "other":  # a valid value of some field, e.g. a string where a number goes
            other_cls = draw(st.sampled_from(TYPES))
            obj[name] = draw(valid_value(other_cls, draw(st.sampled_from(fields_of(other_cls)))))
        else:
            obj[name] = draw(OBJECTS if action == "random" else EDGES)
    obj |= draw(st.dictionaries(st.text(max_size=12), OBJECTS, max_size=2))
    order = draw(st.permutations(list(obj)))
    return {k: obj[k] for k in order}


def packb(obj, single_float: bool = False) -> bytes:
    """msgpack bytes of `obj`; `single_float`: floats as float32 where they fit (as a foreign
    writer may send them), float64 otherwise."""
    if single_float:
        try:
            return msgpack.packb(obj, use_bin_type=True, use_single_float=True)
        except OverflowError:  # a float beyond float32
            pass
    return msgpack.packb(obj, use_bin_type=True)


#: 8-byte words to put in place of a float64 or uint64 value
_SPECIAL_FLOATS = [math.nan, -math.nan, math.inf, -math.inf, -0.0, 1e308, -1e308, 5e-324, -1.0]
SPECIAL_WORDS = st.one_of(
    st.sampled_from([struct.pack(">d", x) for x in _SPECIAL_FLOATS]),
    st.sampled_from([struct.pack(">d", x) for x in _SPECIAL_FLOATS]),
    st.floats().map(lambda x: struct.pack(">d", x)),
    st.binary(min_size=8, max_size=8),
)


@st.composite
def mutated_encodings(draw) -> bytes:
    """A valid canonical encoding with 1-4 mutations of its numbers or of any of its bytes."""
    msg = draw(messages())
    data = bytearray(encode(msg))
    values = [off for _, off, kind in wire_layout(type(msg)) if kind != "str8"]
    # half of the examples change only numbers (the field checks), the others the structure too
    ops = ["value", "special"]
    if draw(st.booleans()):
        ops += ["flip", "set", "insert", "delete", "truncate", "splice"]
    for _ in range(draw(st.integers(1, 4))):
        op = draw(st.sampled_from(ops))
        i = draw(st.integers(0, max(0, len(data) - 1)))
        if op == "value":  # one byte of a number: other values, out of range
            i = draw(st.sampled_from(values)) + draw(st.integers(0, 7))
            if i < len(data):
                data[i] = draw(st.integers(0, 255))
        elif op == "special":  # a whole number: NaN, inf, huge, tiny, any 8 bytes
            i = draw(st.sampled_from(values))
            if i + 8 <= len(data):
                data[i : i + 8] = draw(SPECIAL_WORDS)
        elif op == "flip" and data:
            data[i] ^= 1 << draw(st.integers(0, 7))
        elif op == "set" and data:
            data[i] = draw(st.sampled_from([0x00, 0x7F, 0x80, 0xC0, 0xC1, 0xCB, 0xCF, 0xD9, 0xFF]))
        elif op == "insert":
            data[i:i] = draw(st.binary(min_size=1, max_size=8))
        elif op == "delete":
            del data[i : i + draw(st.integers(1, 8))]
        elif op == "truncate":
            del data[i:]
        elif op == "splice":  # a piece of another valid message
            other = encode(draw(messages()))
            j = draw(st.integers(0, len(other) - 1))
            data[i:i] = other[j : j + draw(st.integers(1, 24))]
    return bytes(data)


# --- checks -------------------------------------------------------------------------------------


def float_bits(x: float) -> bytes:
    return struct.pack(">d", x)


def assert_same_message(out, msg) -> None:
    """`out` equals `msg` field by field, floats bit for bit (0.0 is not -0.0)."""
    assert type(out) is type(msg)
    for name in fields_of(type(msg)):
        a, b = getattr(out, name), getattr(msg, name)
        if isinstance(a, float):
            assert type(a) is float
            assert float_bits(a) == float_bits(float(b)), (name, a, b)
        else:
            assert type(a) is type(b) and a == b, (name, a, b)


def check_any_bytes(data: bytes) -> int:
    """Every decoder returns one of its types or raises DecodeError; a message it returns
    re-encodes (the codec never returns what `encode` would refuse) to the same message.
    Returns how many decoders accepted `data`."""
    accepted = 0
    for stream, dec, types in DECODERS:
        try:
            msg = dec.decode(data)
        except DecodeError:
            continue
        accepted += 1
        assert type(msg) in types, (stream, msg)
        assert_same_message(dec.decode(encode(msg)), msg)
    return accepted


# --- (a) any bytes in: a message or DecodeError -------------------------------------------------


@prop(200)
@given(st.binary(max_size=MAX_PAYLOAD_BYTES + 8))
def test_random_bytes_decode_or_raise_decode_error(data):
    check_any_bytes(data)


@prop(300)
@given(mutated_encodings())
def test_mutated_encodings_decode_or_raise_decode_error(data):
    check_any_bytes(data)


@prop(120)
@given(OBJECTS, st.booleans())
def test_random_msgpack_objects_decode_or_raise_decode_error(obj, single_float):
    check_any_bytes(packb(obj, single_float))


@prop(250)
@given(message_like_maps(), st.booleans())
def test_message_like_maps_decode_or_raise_decode_error(obj, single_float):
    check_any_bytes(packb(obj, single_float))


def test_the_generators_reach_both_outcomes():
    """The mutation and map generators produce accepted messages, not only garbage (else
    the properties above would test only the rejection path)."""
    seen = {"ok": 0, "rejected": 0}

    @prop(150)
    @given(st.one_of(mutated_encodings(), message_like_maps().map(packb)))
    def sample(data):
        seen["ok" if check_any_bytes(data) else "rejected"] += 1

    sample()
    assert seen["ok"] >= 10 and seen["rejected"] >= 10, seen


# --- (b) round trips of valid messages -----------------------------------------------------------


@prop(50)
@pytest.mark.parametrize("cls", TYPES, ids=lambda c: c.TYPE)
@given(data=st.data())
def test_valid_messages_round_trip_bit_for_bit(cls, data):
    msg = data.draw(messages(cls))
    wire = encode(msg)
    assert len(wire) <= MAX_PAYLOAD_BYTES
    for dec in (Decoder(), Decoder(cls), Decoder.for_stream(cls.TYPE)):
        assert_same_message(dec.decode(wire), msg)
    # a foreign writer (plain msgpack, any key order, ints where floats go) is read the same way
    plain = {"type": cls.TYPE, "v": 1} | {n: getattr(msg, n) for n in reversed(fields_of(cls))}
    assert_same_message(Decoder(cls).decode(packb(plain)), msg)
    # and the canonical bytes are canonical: the decoded message encodes to the same bytes
    assert encode(Decoder(cls).decode(wire)) == wire


# --- (c) encode rejects exactly what decode rejects ----------------------------------------------


def _field_value_for_rejection(cls: type, name: str) -> st.SearchStrategy:
    """Values of one field, valid and not: out of range, non-finite, wrong type, bad strings."""
    invalid = [OBJECTS, EDGES]
    rng = field_range(cls, name)
    if rng is not None:
        lo, hi = rng
        invalid += [
            st.floats(max_value=lo, exclude_max=True, allow_nan=False),
            st.floats(min_value=hi, exclude_min=True, allow_nan=False),
            st.sampled_from([math.nextafter(lo, -math.inf), math.nextafter(hi, math.inf)]),
        ]
    if name in _UINTS:
        invalid += [st.integers(INT64_MIN, -1), st.floats(0, 1e19)]
    if name in _STRINGS or name in _CHOICES:
        invalid += [
            st.text(max_size=MAX_STR_LEN + 8),
            st.text(ASCII, min_size=MAX_STR_LEN + 1, max_size=MAX_STR_LEN + 8),
        ]
    return st.one_of(valid_value(cls, name), *invalid)


@st.composite
def one_field_changed(draw):
    """(cls, field values) of a valid message of `cls` with one field set to any value."""
    msg = draw(messages())
    cls = type(msg)
    name = draw(st.sampled_from(fields_of(cls)))
    values = {n: getattr(msg, n) for n in fields_of(cls)}
    values[name] = draw(_field_value_for_rejection(cls, name))
    return cls, values


def _outcome(fn):
    try:
        return "ok", fn()
    except DecodeError as exc:
        return "rejected", str(exc)


@prop(300)
@given(one_field_changed())
def test_encode_rejects_exactly_what_decode_rejects(case):
    cls, values = case
    enc_kind, enc = _outcome(lambda: encode(cls(**values)))
    wire_map = {"v": 1, "type": cls.TYPE, **values}
    dec_kind, dec = _outcome(lambda: Decoder(cls).decode(packb(wire_map)))
    assert enc_kind == dec_kind, (values, enc, dec)
    if enc_kind == "ok":
        assert_same_message(dec, Decoder(cls).decode(enc))
    elif len(packb(wire_map)) <= MAX_PAYLOAD_BYTES:
        assert enc == dec  # the same rule names the same field and value
    else:  # decode refuses an oversized payload before looking at its fields
        assert dec.startswith("payload of ")


@prop(50)
@given(st.data(), st.integers(2**64, 2**80) | st.integers(-(2**80), INT64_MIN - 1))
def test_integers_msgpack_cannot_carry_are_rejected_by_encode(data, value):
    """An int outside msgpack's int64/uint64 cannot reach a decoder: encode must refuse it."""
    msg = data.draw(messages())
    cls = type(msg)
    numeric = [n for n in fields_of(cls) if n in _UINTS or field_range(cls, n)]
    name = data.draw(st.sampled_from(numeric))
    with pytest.raises(DecodeError, match=f"bad `{name}`"):
        encode(dataclasses.replace(msg, **{name: value}))
    with pytest.raises(OverflowError):
        packb({name: value})


def test_encode_rejects_an_int_beyond_float_range_with_decode_error():
    with pytest.raises(DecodeError, match="bad `time_s`"):
        encode(Measurement(0, 10**400, 1.0, 48.0, 25.0))
