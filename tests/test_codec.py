"""Wire codec: round trips, plain-msgpack compatibility, and every rejection rule."""

from __future__ import annotations

import dataclasses
import math
import struct

import msgpack
import pytest

from codec import (
    MAX_PAYLOAD_BYTES,
    SCHEMA_VERSION,
    DecodeError,
    Decoder,
    Estimate,
    Measurement,
    Reference,
    RunControl,
    encode,
)
from codec.keys import STREAMS, alive_prefix, key, liveliness_key, validate_rig
from codec.messages import MAX_STR_LEN, STREAM_TYPES, UINT64_MAX, encode_fields, wire_layout

pytestmark = pytest.mark.timeout(30)

SAMPLES = [
    Measurement(seq=0, time_s=0.0, current_A=-12.25, voltage_V=50.4, temperature_C=25.0),
    Measurement(seq=UINT64_MAX, time_s=7532.0, current_A=1e-300, voltage_V=0.0, temperature_C=-40),
    Reference(seq=5, time_s=0.5, soc=0.6, current_true_A=-12.0),
    Estimate(seq=5, time_s=0.5, soc=0.61, model="layout2:3f2a9c1e", compute_us=5.25),
    Estimate(seq=6, time_s=0.6, soc=-0.2, model="coulomb", compute_us=0.0),
    RunControl(
        seq=0,
        event="start",
        run_id="r1",
        dataset="test_a",
        samples=75320,
        sample_period_s=0.1,
        initial_soc=0.9,
    ),
    RunControl(
        seq=1, event="end", run_id="r1", dataset="", samples=0, sample_period_s=0.1, initial_soc=0
    ),
]


def fields_of(msg) -> dict:
    return {f.name: getattr(msg, f.name) for f in dataclasses.fields(msg)}


def measurement_map(**overrides) -> dict:
    m = {"v": 1, "type": "measurement", "seq": 1, "time_s": 0.1}
    m |= {"current_A": 3.0, "voltage_V": 48.0, "temperature_C": 25.0}
    m.update(overrides)
    return {k: v for k, v in m.items() if v is not ...}


def decode_map(obj, decoder=None):
    return (decoder or Decoder(Measurement)).decode(msgpack.packb(obj, use_bin_type=True))


@pytest.mark.parametrize("msg", SAMPLES, ids=lambda m: type(m).__name__)
def test_round_trip_is_exact(msg):
    data = encode(msg)
    assert len(data) <= MAX_PAYLOAD_BYTES
    out = Decoder(type(msg)).decode(data)
    assert out == msg
    assert type(out) is type(msg)
    for name, value in fields_of(msg).items():  # bit for bit; ints become floats in float fields
        if isinstance(value, float):
            assert type(getattr(out, name)) is float


@pytest.mark.parametrize("msg", SAMPLES, ids=lambda m: type(m).__name__)
def test_plain_msgpack_reads_our_messages(msg):
    obj = msgpack.unpackb(encode(msg), raw=False)
    assert obj["v"] == SCHEMA_VERSION == 1
    assert obj["type"] == type(msg).TYPE
    assert list(obj)[:3] == ["v", "type", "seq"]
    expected = {n: (float(v) if isinstance(v, float) else v) for n, v in fields_of(msg).items()}
    assert {k: v for k, v in obj.items() if k not in ("v", "type")} == expected


def test_plain_msgpack_writer_is_accepted():
    # what a foreign client writes: ints for integral floats, keys in any order, single floats
    obj = {"temperature_C": 25, "voltage_V": 48, "current_A": 2, "time_s": 1, "seq": 7}
    obj |= {"type": "measurement", "v": 1}
    out = decode_map(obj)
    assert out == Measurement(seq=7, time_s=1.0, current_A=2.0, voltage_V=48.0, temperature_C=25.0)
    assert all(type(getattr(out, n)) is float for n in ("time_s", "current_A", "voltage_V"))
    single = msgpack.packb(measurement_map(current_A=1.5), use_single_float=True)
    assert Decoder(Measurement).decode(single).current_A == 1.5


def test_floats_are_float64_on_the_wire():
    msg = Reference(seq=0, time_s=0.1, soc=1 / 3, current_true_A=math.pi)
    assert b"\xcb" in encode(msg)  # float64 marker
    assert Decoder(Reference).decode(encode(msg)).soc == 1 / 3


def test_numpy_scalars_are_encoded_as_python_numbers():
    np = pytest.importorskip("numpy")
    msg = Measurement(np.int64(3), np.float64(0.3), np.float32(1.5), np.float64(48), 25)
    out = Decoder(Measurement).decode(encode(msg))
    assert out == Measurement(3, 0.3, 1.5, 48.0, 25.0)


def test_extra_keys_are_ignored():
    out = decode_map(measurement_map(future_field=[1, 2], humidity_pct=40.0))
    assert out.seq == 1


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        ({"current_A": "abc"}, "bad `current_A`: expected a finite number, got 'abc'"),
        ({"current_A": True}, "bad `current_A`: expected a finite number, got True"),
        ({"voltage_V": float("nan")}, "bad `voltage_V`: expected a finite number, got nan"),
        ({"time_s": float("inf")}, "bad `time_s`: expected a finite number, got inf"),
        ({"temperature_C": None}, "bad `temperature_C`: expected a finite number, got None"),
        ({"voltage_V": -1.0}, "bad `voltage_V`: -1.0 outside [0, 1000]"),
        ({"time_s": -0.1}, "bad `time_s`: -0.1 outside"),
        ({"seq": -1}, "bad `seq`: -1 outside [0, 2**64-1]"),
        ({"seq": 1.0}, "bad `seq`: expected an unsigned integer, got 1.0"),
        ({"seq": False}, "bad `seq`: expected an unsigned integer, got False"),
        ({"seq": "1"}, "bad `seq`: expected an unsigned integer, got '1'"),
        ({"voltage_V": ...}, "missing field `voltage_V` in measurement message"),
        ({"v": 2}, "unsupported schema version `v`=2"),
        ({"v": "1"}, "unsupported schema version `v`='1'"),
        ({"v": ...}, "missing field `v`"),
        ({"type": "bogus"}, "unknown message type `type`='bogus'"),
        ({"type": ...}, "missing field `type`"),
        ({"type": "estimate"}, "unexpected message type 'estimate' on this stream"),
    ],
)
def test_bad_fields_are_named(overrides, message):
    with pytest.raises(DecodeError) as err:
        decode_map(measurement_map(**overrides))
    assert message in str(err.value)


def test_soc_ranges():
    ref = {"v": 1, "type": "reference", "seq": 0, "time_s": 0.0, "current_true_A": 1.0}
    dec = Decoder(Reference)
    assert decode_map(ref | {"soc": 1.05}, dec).soc == 1.05
    assert decode_map(ref | {"soc": -0.05}, dec).soc == -0.05
    with pytest.raises(DecodeError, match=r"bad `soc`: 1\.06 outside \[-0\.05, 1\.05\]"):
        decode_map(ref | {"soc": 1.06}, dec)
    est = {"v": 1, "type": "estimate", "seq": 0, "time_s": 0.0, "model": "m", "compute_us": 1}
    dec = Decoder(Estimate)
    assert decode_map(est | {"soc": 1.9}, dec).soc == 1.9  # a bad estimate is still scored
    with pytest.raises(DecodeError, match=r"bad `soc`: 2\.5 outside"):
        decode_map(est | {"soc": 2.5}, dec)


def test_strings_are_bounded_and_typed():
    est = {"v": 1, "type": "estimate", "seq": 0, "time_s": 0.0, "soc": 0.5, "compute_us": 1.0}
    dec = Decoder(Estimate)
    assert decode_map(est | {"model": "x" * MAX_STR_LEN}, dec).model == "x" * MAX_STR_LEN
    with pytest.raises(DecodeError, match=r"bad `model`: length 129 outside \[1, 128\]"):
        decode_map(est | {"model": "x" * (MAX_STR_LEN + 1)}, dec)
    with pytest.raises(DecodeError, match=r"bad `model`: length 0"):
        decode_map(est | {"model": ""}, dec)
    with pytest.raises(DecodeError, match=r"bad `model`: expected a string, got b'm'"):
        decode_map(est | {"model": b"m"}, dec)
    run = {"v": 1, "type": "run", "seq": 0, "run_id": "r", "dataset": "d", "samples": 1}
    run |= {"sample_period_s": 0.1, "initial_soc": 0.5}
    with pytest.raises(DecodeError, match=r"bad `event`: expected one of \['start', 'end'\]"):
        decode_map(run | {"event": "pause"}, Decoder(RunControl))


@pytest.mark.parametrize(
    ("data", "message"),
    [
        (b"", "malformed msgpack"),
        (b"\xc1", "malformed msgpack (FormatError)"),
        (b"\x93\x01\x02\x03", "expected a msgpack map, got list"),
        (b"\x81\x01\x02", "malformed msgpack"),  # int map key
        # a valid measurement plus a bin key: every key must be a string
        (
            msgpack.packb({**msgpack.unpackb(encode(SAMPLES[0])), b"x": 2}),
            "malformed msgpack (a map key of type bytes)",
        ),
        (encode(SAMPLES[0]) + b"\x00", "malformed msgpack (ExtraData"),
        (encode(SAMPLES[0])[:-3], "malformed msgpack"),
        (b"\xff" * (MAX_PAYLOAD_BYTES + 1), "payload of 1025 bytes exceeds 1024"),
    ],
)
def test_malformed_payloads(data, message):
    with pytest.raises(DecodeError) as err:
        Decoder(Measurement).decode(data)
    assert message in str(err.value)


def test_encode_validates_like_decode():
    with pytest.raises(DecodeError, match="bad `voltage_V`: expected a finite number, got nan"):
        encode(Measurement(0, 0.0, 1.0, float("nan"), 25.0))
    with pytest.raises(DecodeError, match="bad `model`: length 200"):
        encode(Estimate(0, 0.0, 0.5, "m" * 200, 1.0))
    with pytest.raises(TypeError, match="not a wire message"):
        encode({"v": 1})
    assert isinstance(DecodeError("x"), ValueError)


def test_decoder_accepts_all_types_by_default_and_per_stream():
    dec = Decoder()
    assert [type(dec.decode(encode(m))) for m in SAMPLES] == [type(m) for m in SAMPLES]
    for stream, cls in STREAM_TYPES.items():
        assert Decoder.for_stream(stream).decode(encode(next(m for m in SAMPLES if type(m) is cls)))
    with pytest.raises(ValueError, match="unknown stream 'bogus'"):
        Decoder.for_stream("bogus")
    with pytest.raises(ValueError, match="not a wire message type"):
        Decoder(dict)


def test_decode_accepts_bytes_like():
    data = encode(SAMPLES[0])
    dec = Decoder(Measurement)
    assert dec.decode(bytearray(data)) == dec.decode(memoryview(data)) == SAMPLES[0]


def test_messages_are_frozen():
    with pytest.raises(AttributeError):
        SAMPLES[0].seq = 3  # type: ignore[misc]


def test_keys():
    assert key("default", "measurement") == "soc-hil/default/plant/measurement"
    assert key("rig-2", "reference") == "soc-hil/rig-2/plant/reference"
    assert key("a", "run") == "soc-hil/a/plant/run"
    assert key("a", "estimate") == "soc-hil/a/estimator/estimate"
    assert liveliness_key("a", "evaluator") == "soc-hil/a/alive/evaluator"
    assert alive_prefix("a") == "soc-hil/a/alive/*"
    assert set(STREAMS) == set(STREAM_TYPES)
    with pytest.raises(ValueError, match="unknown stream 'x'"):
        key("a", "x")


@pytest.mark.parametrize(
    "rig", ["", "a/b", "a*", "**", "a?b", "a#b", "$x", "a b", ".", "-x", "x" * 65]
)
def test_bad_rig_names_are_rejected(rig):
    with pytest.raises(ValueError, match="bad rig name"):
        validate_rig(rig)
    with pytest.raises(ValueError, match="bad rig name"):
        key(rig, "measurement")


def test_bad_role_is_rejected():
    with pytest.raises(ValueError, match="bad role name 'a/b'"):
        liveliness_key("default", "a/b")


@pytest.mark.parametrize("msg", SAMPLES, ids=lambda m: type(m).__name__)
def test_canonical_layout_has_fixed_offsets(msg):
    data = encode(msg)
    layout = wire_layout(type(msg))
    numbers = [(n, off, kind) for n, off, kind in layout if kind != "str8"]
    assert [n for n, _, _ in layout] == [n for n, _, k in numbers] + [
        n for n, _, k in layout if k == "str8"
    ]
    for name, offset, kind in numbers:
        marker = b"\xcf" if kind == "uint64" else b"\xcb"
        assert data[offset - 1 : offset] == marker
        (value,) = struct.unpack(">Q" if kind == "uint64" else ">d", data[offset : offset + 8])
        assert value == getattr(msg, name)
    # other values of the same type: same bytes everywhere except inside the numbers
    changes = {"seq": msg.seq // 2 + 1}
    changes |= {"time_s": 123.5} if hasattr(msg, "time_s") else {"initial_soc": 0.25}
    other = dataclasses.replace(msg, **changes)
    changed = {i for i, (x, y) in enumerate(zip(data, encode(other), strict=False)) if x != y}
    allowed = {i for _, off, _ in numbers for i in range(off, off + 8)}
    assert changed <= allowed


def test_fixed_layout_client_template():
    """What a Simulink Byte Pack block does: patch the numbers into a constant template."""
    template = bytearray(encode(Measurement(0, 0.0, 0.0, 0.0, 0.0)))
    offsets = {n: off for n, off, _ in wire_layout(Measurement)}
    struct.pack_into(">Q", template, offsets["seq"], 41)
    for name, value in (("time_s", 4.1), ("current_A", -30.5), ("voltage_V", 51.2)):
        struct.pack_into(">d", template, offsets[name], value)
    struct.pack_into(">d", template, offsets["temperature_C"], 31.0)
    assert Decoder(Measurement).decode(bytes(template)) == Measurement(41, 4.1, -30.5, 51.2, 31.0)
    # and reading an estimate at fixed offsets, ignoring the trailing model string
    data = encode(Estimate(41, 4.1, 0.55, "layout1:00ff00ff", 6.0))
    off = {n: o for n, o, _ in wire_layout(Estimate)}
    assert struct.unpack_from(">Q", data, off["seq"])[0] == 41
    assert struct.unpack_from(">d", data, off["soc"])[0] == 0.55
    assert struct.unpack_from(">d", data, off["compute_us"])[0] == 6.0


def test_strings_must_be_printable_ascii():
    with pytest.raises(DecodeError, match="bad `model`: expected printable ASCII, got 'mödel'"):
        encode(Estimate(0, 0.0, 0.5, "mödel", 1.0))
    est = {"v": 1, "type": "estimate", "seq": 0, "time_s": 0.0, "soc": 0.5, "compute_us": 1.0}
    with pytest.raises(DecodeError, match="bad `model`: expected printable ASCII"):
        decode_map(est | {"model": "a\nb"}, Decoder(Estimate))


@pytest.mark.parametrize("msg", SAMPLES, ids=lambda m: type(m).__name__)
def test_canonical_fast_path_agrees_with_the_full_path(msg):
    canonical = encode(msg)
    obj = msgpack.unpackb(canonical, raw=False) | {"later_field": 1}  # not canonical
    other = msgpack.packb(obj, use_bin_type=True)
    decoder = Decoder(type(msg))
    assert decoder.decode(canonical) == decoder.decode(other) == msg


@pytest.mark.parametrize("value", [math.nan, math.inf, 1e9])
def test_canonical_payload_with_a_bad_value_is_named(value):
    data = bytearray(encode(SAMPLES[0]))
    offset = dict((n, o) for n, o, _ in wire_layout(Measurement))["current_A"]
    data[offset : offset + 8] = struct.pack(">d", value)
    with pytest.raises(DecodeError, match="current_A"):
        Decoder(Measurement).decode(bytes(data))


def test_canonical_payload_with_a_bad_string_is_named():
    msg = SAMPLES[3]
    data = encode(msg).replace(b"layout2", b"layout\x07")
    with pytest.raises(DecodeError, match="model"):
        Decoder(Estimate).decode(data)


@pytest.mark.parametrize("msg", SAMPLES, ids=lambda m: type(m).__name__)
def test_field_tuples_are_the_messages_own(msg):
    """encode_fields / decode_fields: the hot paths without message objects give the same bytes,
    values and errors as encode / decode, for canonical and for other encodings."""
    cls = type(msg)
    values = dataclasses.astuple(msg)
    canonical = encode(msg)
    assert encode_fields(cls, *values) == canonical
    other = msgpack.packb(msgpack.unpackb(canonical, raw=False) | {"later": 1}, use_bin_type=True)
    decoder = Decoder(cls)
    fast, full = decoder.decode_fields(canonical), dataclasses.astuple(decoder.decode(canonical))
    assert fast == decoder.decode_fields(other) == full == values
    assert [type(v) for v in fast] == [type(v) for v in full]


def test_field_tuples_check_like_the_messages():
    # a value not in its normalised form takes the full path: converted, or named
    assert encode_fields(Measurement, 3, 1, 2, 50, 25) == encode(Measurement(3, 1, 2, 50, 25))
    with pytest.raises(DecodeError, match="current_A"):
        encode_fields(Measurement, 3, 1.0, math.nan, 50.0, 25.0)
    data = bytearray(encode(SAMPLES[0]))
    offset = dict((n, o) for n, o, _ in wire_layout(Measurement))["voltage_V"]
    data[offset : offset + 8] = struct.pack(">d", math.inf)
    with pytest.raises(DecodeError, match="voltage_V"):
        Decoder(Measurement).decode_fields(bytes(data))
    with pytest.raises(DecodeError, match="unexpected message type 'estimate'"):
        Decoder(Measurement).decode_fields(encode(SAMPLES[3]))
    with pytest.raises(DecodeError, match="exceeds"):
        Decoder(Measurement).decode_fields(bytes(MAX_PAYLOAD_BYTES + 1))
    with pytest.raises(TypeError, match="one message type"):
        Decoder().decode_fields(encode(SAMPLES[0]))
    with pytest.raises(TypeError, match="not a wire message type"):
        encode_fields(dict, 1)
