"""Batch wire messages (codec.batch, docs/fleet.md "Batch streams").

- round trips bit for bit (NaN payloads, -0.0, bad rows included);
- a stock msgpack client: a message built with plain ``msgpack.packb`` and ``struct.pack`` as
  docs/fleet.md describes decodes, and an encoded one reads back with them;
- every structural fault raises DecodeError naming its field; bad row values are masked, not
  rejected; size limits; the decoder raises nothing but DecodeError (hypothesis, derandomized);
- the work per message does not grow with its rows (calls counted; the time is in
  bench/bench_codec_batch.py).
"""

from __future__ import annotations

import functools
import math
import struct
import sys

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from codec import DecodeError, RunControl
from codec import batch as codec_batch
from codec.batch import (
    MAX_BATCH_BYTES,
    MAX_BATCH_ROWS,
    BatchStart,
    EstimateBatch,
    MeasurementBatch,
    decode_estimate_batch,
    decode_measurement_batch,
    encode_batch,
)

pytestmark = pytest.mark.timeout(120)

_PROPS = settings(
    derandomize=True,
    database=None,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)


def bits(a) -> np.ndarray:
    a = np.asarray(a)
    return a.view(np.uint64) if a.dtype == np.float64 else a


def same(a, b) -> bool:
    a, b = np.asarray(a), np.asarray(b)
    return a.dtype == b.dtype and np.array_equal(bits(a), bits(b))


START = BatchStart(
    slot=7,
    rig="fleet-07",
    run_id="run-2024-05-01",
    dataset="test_b",
    samples=75_320,
    sample_period_s=0.1,
    initial_soc=0.8,
    level="pack",
)


def measurement_batch(n: int = 50, seed: int = 0, **kw) -> MeasurementBatch:
    rng = np.random.default_rng(seed)
    cols = dict(
        seq=12,
        slot=rng.permutation(3 * n)[:n].astype(np.uint32),
        sample=rng.integers(0, 2**63, n, dtype=np.uint64),
        time_s=rng.uniform(0.0, 1e4, n),
        current_A=rng.normal(5.0, 30.0, n),
        voltage_V=rng.uniform(44.0, 56.0, n),
        temperature_C=rng.uniform(10.0, 40.0, n),
        starts=(START,),
        ends=(3, 9),
    )
    cols.update(kw)
    return MeasurementBatch(**cols)


def estimate_batch(n: int = 50, seed: int = 1, **kw) -> EstimateBatch:
    rng = np.random.default_rng(seed)
    cols = dict(
        seq=12,
        model="layout2:3f2a9c1e",
        compute_us=812.5,
        slot=rng.permutation(3 * n)[:n].astype(np.uint32),
        sample=rng.integers(0, 2**63, n, dtype=np.uint64),
        time_s=rng.uniform(0.0, 1e4, n),
        soc=rng.uniform(0.0, 1.0, n),
        dropped=4,
    )
    cols.update(kw)
    return EstimateBatch(**cols)


MEAS_COLS = ("slot", "sample", "time_s", "current_A", "voltage_V", "temperature_C")
EST_COLS = ("slot", "sample", "time_s", "soc")


def assert_same_measurements(a: MeasurementBatch, b: MeasurementBatch) -> None:
    assert a.seq == b.seq and a.starts == b.starts and a.ends == b.ends
    for name in MEAS_COLS:
        assert same(getattr(a, name), getattr(b, name)), name
    assert np.array_equal(a.valid, b.valid) and a.n_invalid == b.n_invalid


# --- round trips -------------------------------------------------------------------------------


def test_measurement_batch_round_trips_bit_for_bit():
    weird = np.array([math.nan, -0.0, math.inf, 5e-324, -math.inf, 1e-300])
    weird[0] = np.frombuffer(struct.pack("<Q", 0x7FF8_0000_DEAD_BEEF), "<f8")[0]  # a NaN payload
    m = measurement_batch(6, current_A=weird)
    back = decode_measurement_batch(encode_batch(m))
    assert_same_measurements(back, m)
    assert back.valid.tolist() == [False, True, False, True, False, True] and back.n_invalid == 3
    assert back.current_A.dtype == np.dtype("<f8") and back.slot.dtype == np.dtype("<u4")
    assert not back.current_A.flags.writeable  # a view of the payload, not a copy
    for n in (0, 1, 1000):
        m = measurement_batch(n, seed=n, starts=(), ends=())
        assert_same_measurements(decode_measurement_batch(encode_batch(m)), m)
        assert len(m) == n


def test_estimate_batch_round_trips_bit_for_bit():
    e = estimate_batch(300)
    back = decode_estimate_batch(encode_batch(e))
    assert (back.seq, back.model, back.compute_us, back.dropped) == (12, e.model, 812.5, 4)
    for name in EST_COLS:
        assert same(getattr(back, name), getattr(e, name)), name
    assert back.valid.all() and back.n_invalid == 0 and len(back) == 300
    empty = estimate_batch(0, dropped=0)
    assert len(decode_estimate_batch(encode_batch(empty))) == 0


def test_a_start_entry_is_a_per_rig_run_start():
    rc = START.run_control(seq=3)
    assert rc == RunControl(3, "start", START.run_id, "test_b", 75_320, 0.1, 0.8, "pack")
    assert BatchStart(1, "r", "x", "", 0, 1, 1).level == "pack"
    assert isinstance(BatchStart(1, "r", "x", "", 0, 1, 1).sample_period_s, float)


# --- a stock msgpack client ---------------------------------------------------------------------


def test_a_message_of_a_stock_msgpack_client_decodes():
    n = 3
    slot, sample = [5, 2, 9], [10, 11, 12]
    t, i, v, temp = [0.1, 0.2, 0.3], [1.5, math.nan, -3.0], [50.0, 51.0, 52.0], [25.0] * 3
    payload = msgpack.packb(
        {
            "type": "measurement_batch",  # any key order
            "v": 1,
            "seq": 0,
            "slot": struct.pack(f"<{n}I", *slot),
            "sample": struct.pack(f"<{n}Q", *sample),
            "time_s": struct.pack(f"<{n}d", *t),
            "current_A": struct.pack(f"<{n}d", *i),
            "voltage_V": struct.pack(f"<{n}d", *v),
            "temperature_C": struct.pack(f"<{n}d", *temp),
            "starts": [
                {
                    "slot": 9,
                    "rig": "lab-3",
                    "run_id": "r1",
                    "dataset": "",
                    "samples": 100,
                    "sample_period_s": 1,  # an int where a float is expected
                    "initial_soc": 0.5,
                    "firmware": "2.1",  # unknown keys are ignored
                }
            ],
            "ends": [2],
            "gateway_build": "abc",
        },
        use_bin_type=True,
    )
    m = decode_measurement_batch(payload)
    assert m.seq == 0 and m.slot.tolist() == slot and m.sample.tolist() == sample
    assert m.time_s.tolist() == t and m.voltage_V.tolist() == v
    assert m.valid.tolist() == [True, False, True] and m.n_invalid == 1
    assert m.starts == (BatchStart(9, "lab-3", "r1", "", 100, 1.0, 0.5, "pack"),)
    assert m.ends == (2,)
    reply = msgpack.packb(
        {
            "v": 1,
            "type": "estimate_batch",
            "seq": 0,
            "model": "coulomb:25Ah",
            "compute_us": 3,
            "slot": struct.pack("<2I", 5, 9),
            "sample": struct.pack("<2Q", 10, 12),
            "time_s": struct.pack("<2d", 0.1, 0.3),
            "soc": struct.pack("<2d", 0.61, 0.5),
            "dropped": 1,
        }
    )
    e = decode_estimate_batch(reply)
    assert e.slot.tolist() == [5, 9] and e.soc.tolist() == [0.61, 0.5] and e.compute_us == 3.0


def test_an_encoded_message_reads_with_plain_msgpack_and_struct():
    m = measurement_batch(4)
    d = msgpack.unpackb(encode_batch(m), raw=False)
    assert list(d) == [
        "v",
        "type",
        "seq",
        "starts",
        "ends",
        "slot",
        "sample",
        "time_s",
        "current_A",
        "voltage_V",
        "temperature_C",
    ]
    assert (d["v"], d["type"], d["seq"], d["ends"]) == (1, "measurement_batch", 12, [3, 9])
    assert d["starts"] == [
        {
            "slot": 7,
            "rig": "fleet-07",
            "run_id": "run-2024-05-01",
            "dataset": "test_b",
            "samples": 75_320,
            "sample_period_s": 0.1,
            "initial_soc": 0.8,
            "level": "pack",
        }
    ]
    assert all(type(d[c]) is bytes for c in MEAS_COLS)
    assert list(struct.unpack("<4I", d["slot"])) == m.slot.tolist()
    assert list(struct.unpack("<4Q", d["sample"])) == m.sample.tolist()
    for c in MEAS_COLS[2:]:
        assert list(struct.unpack("<4d", d[c])) == getattr(m, c).tolist()
    # without starts and ends, those keys are left out
    d = msgpack.unpackb(encode_batch(measurement_batch(2, starts=(), ends=())))
    assert "starts" not in d and "ends" not in d
    e = msgpack.unpackb(encode_batch(estimate_batch(2)))
    assert list(e) == [
        "v",
        "type",
        "seq",
        "model",
        "compute_us",
        "slot",
        "sample",
        "time_s",
        "soc",
        "dropped",
    ]
    assert struct.unpack("<2d", e["soc"]) == tuple(estimate_batch(2).soc.tolist())


# --- structural errors name their field --------------------------------------------------------


def _wire(msg) -> dict:
    return msgpack.unpackb(encode_batch(msg), raw=False)


def _start_map(**kw) -> dict:
    d = _wire(measurement_batch(2))["starts"][0]
    d.update(kw)
    return {k: v for k, v in d.items() if v is not _DROP}


_DROP = object()

MEASUREMENT_FAULTS = [
    ("v", 2, r"`v`=2"),
    ("v", True, r"`v`=True"),
    ("v", "1", r"`v`='1'"),
    ("v", _DROP, r"missing field `v`"),
    ("type", "estimate_batch", r"bad `type`: expected 'measurement_batch'"),
    ("type", "measurement", r"bad `type`"),
    ("type", 3, r"bad `type`"),
    ("type", _DROP, r"missing field `type`"),
    ("seq", -1, r"bad `seq`"),
    ("seq", 1.0, r"bad `seq`"),
    ("seq", False, r"bad `seq`"),
    ("seq", _DROP, r"missing field `seq`"),
    ("starts", {"slot": 1}, r"bad `starts`"),
    ("starts", [5], r"bad `starts\[0\]`: expected a map"),
    ("starts", [_start_map(rig=_DROP)], r"missing field `starts\[0\].rig`"),
    ("starts", [_start_map(rig="a/b")], r"bad `starts\[0\].rig`"),
    ("starts", [_start_map(rig="*")], r"bad `starts\[0\].rig`"),
    ("starts", [_start_map(rig=b"x")], r"bad `starts\[0\].rig`"),
    ("starts", [_start_map(run_id="")], r"bad `starts\[0\].run_id`"),
    ("starts", [_start_map(run_id="x" * 129)], r"bad `starts\[0\].run_id`"),
    ("starts", [_start_map(dataset="caf\u00e9")], r"bad `starts\[0\].dataset`"),
    ("starts", [_start_map(samples=-1)], r"bad `starts\[0\].samples`"),
    ("starts", [_start_map(sample_period_s=0.0)], r"bad `starts\[0\].sample_period_s`"),
    ("starts", [_start_map(initial_soc=math.nan)], r"bad `starts\[0\].initial_soc`"),
    ("starts", [_start_map(initial_soc=1.5)], r"bad `starts\[0\].initial_soc`"),
    ("starts", [_start_map(level="module")], r"bad `starts\[0\].level`"),
    ("starts", [_start_map(slot=2**32)], r"bad `starts\[0\].slot`"),
    ("starts", [_start_map(slot=-1)], r"bad `starts\[0\].slot`"),
    ("starts", [_start_map(), _start_map()], r"bad `starts\[1\].slot`: 7 starts twice"),
    ("ends", 3, r"bad `ends`"),
    ("ends", [1, -1], r"bad `ends\[1\]`"),
    ("ends", [2**32], r"bad `ends\[0\]`"),
    ("ends", [1.0], r"bad `ends\[0\]`"),
    ("ends", [4, 5, 4], r"bad `ends\[2\]`: slot 4 ends twice"),
    ("slot", _DROP, r"missing field `slot`"),
    ("current_A", _DROP, r"missing field `current_A`"),
    ("current_A", [1.0, 2.0], r"bad `current_A`: expected a msgpack bin"),
    ("current_A", "ab", r"bad `current_A`: expected a msgpack bin"),
    ("current_A", b"\x00" * 15, r"bad `current_A`: 15 bytes is not a multiple of 8"),
    ("slot", b"\x00" * 7, r"bad `slot`: 7 bytes is not a multiple of 4"),
    ("sample", b"\x00" * 8, r"bad `sample`: 1 rows, `slot` has 2"),
    ("temperature_C", b"\x00" * 24, r"bad `temperature_C`: 3 rows, `slot` has 2"),
]


@pytest.mark.parametrize(("key", "value", "match"), MEASUREMENT_FAULTS)
def test_a_structural_fault_of_a_measurement_batch_names_its_field(key, value, match):
    d = _wire(measurement_batch(2))
    if value is _DROP:
        del d[key]
    else:
        d[key] = value
    with pytest.raises(DecodeError, match=match):
        decode_measurement_batch(msgpack.packb(d))


ESTIMATE_FAULTS = [
    ("type", "measurement_batch", r"bad `type`: expected 'estimate_batch'"),
    ("model", "", r"bad `model`"),
    ("model", "a\nb", r"bad `model`"),
    ("model", _DROP, r"missing field `model`"),
    ("compute_us", math.nan, r"bad `compute_us`"),
    ("compute_us", -1.0, r"bad `compute_us`"),
    ("compute_us", "1", r"bad `compute_us`"),
    ("dropped", -2, r"bad `dropped`"),
    ("dropped", _DROP, r"missing field `dropped`"),
    ("soc", b"\x00" * 9, r"bad `soc`: 9 bytes"),
    ("soc", b"\x00" * 8, r"bad `soc`: 1 rows, `slot` has 2"),
]


@pytest.mark.parametrize(("key", "value", "match"), ESTIMATE_FAULTS)
def test_a_structural_fault_of_an_estimate_batch_names_its_field(key, value, match):
    d = _wire(estimate_batch(2))
    if value is _DROP:
        del d[key]
    else:
        d[key] = value
    with pytest.raises(DecodeError, match=match):
        decode_estimate_batch(msgpack.packb(d))


@pytest.mark.parametrize(
    ("payload", "match"),
    [
        (b"\xc1", "malformed msgpack"),
        (b"", "malformed msgpack"),
        (msgpack.packb([1, 2]), "expected a msgpack map, got list"),
        (msgpack.packb({1: 2}), "malformed msgpack"),  # map keys must be strings
        (msgpack.packb({"v": 1}) + b"\x00", "malformed msgpack"),
        ("text", "malformed msgpack"),
        (12, "expected bytes"),
    ],
)
def test_a_payload_that_is_no_map_is_a_decode_error(payload, match):
    for decode in (decode_measurement_batch, decode_estimate_batch):
        with pytest.raises(DecodeError, match=match):
            decode(payload)


@pytest.mark.parametrize(
    "slots", [[6, 3, 6, 1], [2**32 - 1, 3, 2**32 - 1, 1]], ids=["dense", "sparse"]
)
def test_a_slot_on_two_rows_invalidates_those_rows_only(slots):
    for build, decode in (
        (measurement_batch, decode_measurement_batch),
        (estimate_batch, decode_estimate_batch),
    ):
        d = _wire(build(4))
        d["slot"] = struct.pack("<4I", *slots)
        msg = decode(msgpack.packb(d))
        assert msg.valid.tolist() == [False, True, False, True]
        assert msg.n_invalid == 2 and msg.n_repeated == 2
        # a sender never writes it
        with pytest.raises(DecodeError, match=rf"bad `slot`: {slots[0]} appears on more than one"):
            encode_batch(msg)


def test_building_a_message_checks_the_same_structure():
    with pytest.raises(DecodeError, match=r"bad `slot`: -1 outside"):
        measurement_batch(2, slot=[-1, 5])
    with pytest.raises(DecodeError, match=r"bad `slot`: 4294967296 outside"):
        measurement_batch(2, slot=[2**32, 5])
    with pytest.raises(DecodeError, match=r"bad `slot`: expected unsigned integers"):
        measurement_batch(2, slot=[1.0, 2.0])
    with pytest.raises(DecodeError, match=r"bad `voltage_V`: 3 rows, `slot` has 2"):
        measurement_batch(2, voltage_V=[1.0, 2.0, 3.0])
    with pytest.raises(DecodeError, match=r"bad `current_A`: expected a 1-d column"):
        measurement_batch(2, current_A=np.zeros((2, 1)))
    with pytest.raises(DecodeError, match=r"bad `current_A`: expected numbers"):
        measurement_batch(2, current_A=["a", "b"])
    with pytest.raises(DecodeError, match=r"bad `starts\[1\].slot`: 7 starts twice"):
        measurement_batch(2, starts=(START, START))
    with pytest.raises(DecodeError, match=r"bad `starts\[0\]`: expected a BatchStart"):
        measurement_batch(2, starts=({"slot": 1},))
    with pytest.raises(DecodeError, match=r"bad `start.rig`"):
        BatchStart(1, "no/slash", "r", "", 0, 0.1, 0.5)
    with pytest.raises(DecodeError, match=r"bad `ends\[1\]`: slot 3 ends twice"):
        measurement_batch(2, ends=[3, 3])
    with pytest.raises(DecodeError, match=r"bad `seq`"):
        measurement_batch(2, seq=-3)
    with pytest.raises(DecodeError, match=r"bad `model`"):
        estimate_batch(2, model="")
    with pytest.raises(TypeError, match="not a batch message"):
        encode_batch(START)
    # plain lists are taken, as the wire dtypes
    m = MeasurementBatch(
        1, [1, 2], [3, 4], [0.5, 0.6], [1, 2], [50, 51], [20, 21], ends=np.array([1])
    )
    assert m.slot.dtype == np.dtype("<u4") and m.current_A.dtype == np.dtype("<f8")
    assert m.ends == (1,) and same(decode_measurement_batch(encode_batch(m)).current_A, [1.0, 2.0])


# --- bad rows are masked -----------------------------------------------------------------------


def test_bad_row_values_are_masked_and_counted_not_rejected():
    n = 9
    m = measurement_batch(n, starts=(), ends=())
    i, v, t, temp = (
        m.current_A.copy(),
        m.voltage_V.copy(),
        m.time_s.copy(),
        m.temperature_C.copy(),
    )
    i[0] = math.nan
    i[1] = 10_000.5  # outside CURRENT_RANGE_A
    v[2] = -math.inf
    v[3] = 1000.0  # the range's edge: valid
    t[4] = -0.1
    t[5] = math.inf
    temp[6] = -274.0
    temp[7] = 1e9
    m = measurement_batch(n, current_A=i, voltage_V=v, time_s=t, temperature_C=temp)
    back = decode_measurement_batch(encode_batch(m))
    want = [False, False, False, True, False, False, False, False, True]
    assert back.valid.tolist() == m.valid.tolist() == want and back.n_invalid == 7
    assert same(back.current_A, i) and same(back.time_s, t)  # values kept as sent
    soc = np.array([0.5, -1.0, 2.0, 2.0000001, math.nan])
    e = decode_estimate_batch(encode_batch(estimate_batch(5, soc=soc)))
    assert e.valid.tolist() == [True, True, True, False, False] and e.n_invalid == 2


# --- size limits -------------------------------------------------------------------------------


def test_size_limits(monkeypatch):
    with pytest.raises(DecodeError, match=f"payload of {MAX_BATCH_BYTES + 1} bytes exceeds"):
        decode_measurement_batch(b"\x00" * (MAX_BATCH_BYTES + 1))
    n = MAX_BATCH_ROWS
    full = measurement_batch(n, seed=5, starts=(), ends=(), slot=np.arange(n, dtype=np.uint32))
    data = encode_batch(full)
    assert len(data) < MAX_BATCH_BYTES
    assert len(decode_measurement_batch(data)) == n
    over = dict(msgpack.unpackb(data))
    for c in MEAS_COLS:
        item = 4 if c == "slot" else 8
        over[c] = over[c] + (struct.pack("<I", n) if c == "slot" else b"\x00" * item)
    with pytest.raises(DecodeError, match=rf"bad `slot`: {n + 1} rows exceed {n}"):
        decode_measurement_batch(msgpack.packb(over))
    with pytest.raises(DecodeError, match=rf"bad `slot`: {n + 1} rows exceed {n}"):
        measurement_batch(n + 1, starts=(), ends=())
    with pytest.raises(DecodeError, match=r"bad `ends`: .* entries exceed"):
        measurement_batch(1, ends=list(range(n + 1)))
    monkeypatch.setattr(codec_batch, "MAX_BATCH_BYTES", 1000)
    with pytest.raises(DecodeError, match="message of .* bytes exceeds 1000"):
        encode_batch(measurement_batch(100))
    with pytest.raises(DecodeError, match="payload of .* bytes exceeds 1000"):
        decode_estimate_batch(data[:1001])


# --- only DecodeError --------------------------------------------------------------------------

_GOOD = [encode_batch(measurement_batch(3)), encode_batch(estimate_batch(3))]
_KEYS = [
    "v",
    "type",
    "seq",
    "starts",
    "ends",
    "model",
    "compute_us",
    "dropped",
    *MEAS_COLS,
    "soc",
]
_VALUES = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(-(2**63), 2**64 - 1)
    | st.floats()
    | st.text(max_size=8)
    | st.binary(max_size=40)
    | st.sampled_from(["measurement_batch", "estimate_batch", 1, b"\x00" * 24]),
    lambda inner: (
        st.lists(inner, max_size=4)
        | st.dictionaries(
            st.sampled_from(_KEYS + ["rig", "run_id", "level", "slot"]), inner, max_size=6
        )
    ),
    max_leaves=12,
)


def _decodes_or_decode_error(data) -> None:
    for decode in (decode_measurement_batch, decode_estimate_batch):
        try:
            msg = decode(data)
        except DecodeError:
            continue
        assert len(msg.valid) == len(msg) and msg.n_invalid == int((~msg.valid).sum())


@settings(_PROPS, max_examples=300)
@given(st.binary(max_size=200))
def test_any_bytes_decode_or_raise_decode_error(data):
    _decodes_or_decode_error(data)


@settings(_PROPS, max_examples=300)
@given(st.dictionaries(st.sampled_from(_KEYS), _VALUES, max_size=12))
def test_any_msgpack_map_decodes_or_raises_decode_error(d):
    _decodes_or_decode_error(msgpack.packb(d))


@settings(_PROPS, max_examples=300)
@given(
    st.sampled_from(_GOOD),
    st.lists(st.tuples(st.integers(0, 10_000), st.integers(0, 255)), max_size=4),
    st.integers(0, 10_000),
)
def test_a_damaged_message_decodes_or_raises_decode_error(good, flips, cut):
    data = bytearray(good)
    for pos, byte in flips:
        data[pos % len(data)] = byte
    _decodes_or_decode_error(bytes(data[: max(1, len(data) - cut % 40)]))


@settings(_PROPS, max_examples=200)
@given(st.sampled_from(sorted(_wire(measurement_batch(2)))), _VALUES)
def test_any_field_value_decodes_or_raises_decode_error(key, value):
    d = _wire(measurement_batch(2))
    d[key] = value
    _decodes_or_decode_error(msgpack.packb(d))


# --- cost --------------------------------------------------------------------------------------


def _python_calls(f) -> int:
    """How many function calls (Python functions and builtins) `f()` makes."""
    calls = 0

    def count(frame, event, arg):
        nonlocal calls
        if event in ("call", "c_call"):
            calls += 1

    sys.setprofile(count)
    try:
        f()
    finally:
        sys.setprofile(None)
    return calls


def test_the_work_per_message_does_not_grow_with_its_rows():
    """Columns are converted as whole arrays: a message of 10,000 rows makes as many calls as
    one of 10 (a per-row loop would make thousands more). The time it takes is in
    bench/bench_codec_batch.py."""
    counts = {}
    for n in (10, 10_000):
        m = measurement_batch(n, starts=(START,), ends=(1,))
        e = estimate_batch(n)
        data, data_e = encode_batch(m), encode_batch(e)
        counts[n] = [
            _python_calls(functools.partial(f, x))
            for f, x in (
                (encode_batch, m),
                (decode_measurement_batch, data),
                (encode_batch, e),
                (decode_estimate_batch, data_e),
            )
        ]
    assert counts[10_000] == counts[10], counts
