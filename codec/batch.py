"""Batch wire messages (docs/fleet.md, "Batch streams"): many rigs' samples in one message.

A gateway sends one ``measurement_batch`` per tick (one row per rig sample, the rigs' run starts
and ends alongside) and the estimator answers with one ``estimate_batch``. Each message is one
msgpack map; its columns are msgpack ``bin`` values holding little-endian arrays (``<u4``
uint32, ``<u8`` uint64, ``<f8`` float64), all of the same number of rows ``n`` (0 allowed), read
with ``np.frombuffer`` (no per-row work). Unlike ``codec.messages`` this module needs numpy.

Validation follows ``codec.messages`` (a ``DecodeError`` names the bad field and value;
numbers finite and inside the per-rig ranges; strings printable ASCII ≤ ``MAX_STR_LEN``; rig
names single key chunks; unknown keys ignored; ``v`` must be 1), with one difference: a bad
*row value* (a non-finite current, a voltage out of range, ...) does not reject the message,
nor does a slot on more than one row (all its rows are invalid: which one is right cannot be
told). The message's ``valid`` mask (n,) marks the rows whose values pass the per-rig rules and
``n_invalid`` counts the others, so that a receiver answers the good rows. Structural faults
raise ``DecodeError``: bad msgpack, wrong ``v`` or ``type``, a missing or mistyped field, a
column that is not a ``bin``, whose byte length is not a multiple of its item size or whose
row count differs from ``slot``'s, a bad ``starts`` or ``ends`` entry, and the size limits
(:data:`MAX_BATCH_BYTES`, :data:`MAX_BATCH_ROWS`). ``encode_batch`` checks the same structure,
refuses a slot on two rows (a peer never sends what its partner drops) and writes row values as
given, bit for bit, valid or not.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, ClassVar

import msgpack
import numpy as np

from codec.keys import RIG_CHUNK as _RIG
from codec.keys import validate_rig
from codec.messages import (
    COMPUTE_RANGE_US,
    CURRENT_RANGE_A,
    MAX_STR_LEN,
    RUN_LEVELS,
    SAMPLE_PERIOD_RANGE_S,
    SCHEMA_VERSION,
    SOC_ESTIMATE_RANGE,
    SOC_TRUE_RANGE,
    TEMPERATURE_RANGE_C,
    TIME_RANGE_S,
    UINT64_MAX,
    VOLTAGE_RANGE_V,
    DecodeError,
    RunControl,
    _number,
    _show,
    _string,
    _uint64,
    unpack_map,
)

__all__ = [
    "MAX_BATCH_BYTES",
    "MAX_BATCH_ROWS",
    "SLOT_MAX",
    "BatchStart",
    "MeasurementBatch",
    "EstimateBatch",
    "encode_batch",
    "decode_measurement_batch",
    "decode_estimate_batch",
]

#: largest batch message (msgpack bytes) accepted or produced
MAX_BATCH_BYTES = 16 * 2**20
#: most rows in one batch message (also the most ``starts`` and ``ends`` entries)
MAX_BATCH_ROWS = 100_000
#: largest slot number (slots are uint32)
SLOT_MAX = 2**32 - 1

_F8, _U4, _U8 = np.dtype("<f8"), np.dtype("<u4"), np.dtype("<u8")
# sorting is the general duplicate check; below this many slots per row a count is cheaper
_DENSE_SLOTS_PER_ROW = 8

_check_run_id = _string(1)
_check_dataset = _string(0)
_check_level = _string(1, RUN_LEVELS)
_check_model = _string(1)
_check_period = _number(*SAMPLE_PERIOD_RANGE_S)
_check_initial_soc = _number(*SOC_TRUE_RANGE)
_check_compute = _number(*COMPUTE_RANGE_US)


def _slot_number(name: str, value: Any) -> int:
    v = _uint64(name, value)
    if v > SLOT_MAX:
        raise DecodeError(f"bad `{name}`: {v} outside [0, 2**32-1]")
    return v


# --- messages ----------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class BatchStart:
    """A ``starts`` entry: the run start of one rig, which (re)starts its run in ``slot``."""

    slot: int  # 0 .. 2**32-1
    rig: str  # the rig's name (one key chunk)
    run_id: str
    dataset: str
    samples: int  # samples in the run
    sample_period_s: float  # [s]
    initial_soc: float  # the BMS's stored SOC at power-up (fraction)
    level: str = "pack"  # "pack" | "cell"

    def __post_init__(self) -> None:
        for name, value in _check_start(self, "start").items():
            object.__setattr__(self, name, value)

    @classmethod
    def _checked(cls, values: dict[str, Any]) -> BatchStart:
        """An entry from fields `_check_start` already normalised (not checked twice)."""
        obj = object.__new__(cls)
        for name, value in values.items():
            object.__setattr__(obj, name, value)
        return obj

    def run_control(self, seq: int = 0) -> RunControl:
        """The per-rig run start this entry stands for (``seq`` of that per-rig stream)."""
        return RunControl(
            seq=seq,
            event="start",
            run_id=self.run_id,
            dataset=self.dataset,
            samples=self.samples,
            sample_period_s=self.sample_period_s,
            initial_soc=self.initial_soc,
            level=self.level,
        )


_START_FIELDS = (
    "slot",
    "rig",
    "run_id",
    "dataset",
    "samples",
    "sample_period_s",
    "initial_soc",
    "level",
)


def _ok_text(v: Any, min_len: int) -> bool:
    return type(v) is str and min_len <= len(v) <= MAX_STR_LEN and v.isascii() and v.isprintable()


_P_LO, _P_HI = SAMPLE_PERIOD_RANGE_S
_S_LO, _S_HI = SOC_TRUE_RANGE


def _fast_start(d: dict) -> dict[str, Any] | None:
    """The fields of a start entry already in normalised form and range, else None (the full
    check then converts or names the bad field): a gateway introduces thousands at once."""
    try:
        slot, rig, period, soc = d["slot"], d["rig"], d["sample_period_s"], d["initial_soc"]
        run_id, dataset, samples = d["run_id"], d["dataset"], d["samples"]
    except KeyError:
        return None
    level = d.get("level", "pack")
    if (
        type(slot) is int
        and 0 <= slot <= SLOT_MAX
        and type(samples) is int
        and 0 <= samples <= UINT64_MAX
        and type(period) is float
        and _P_LO <= period <= _P_HI
        and type(soc) is float
        and _S_LO <= soc <= _S_HI
        and level in RUN_LEVELS
        and type(rig) is str
        and _RIG.fullmatch(rig)
        and _ok_text(run_id, 1)
        and _ok_text(dataset, 0)
    ):
        return {
            "slot": slot,
            "rig": rig,
            "run_id": run_id,
            "dataset": dataset,
            "samples": samples,
            "sample_period_s": period,
            "initial_soc": soc,
            "level": level,
        }
    return None


def _check_start(get, where: str) -> dict[str, Any]:
    """The normalised fields of a start entry (an object with attributes or a dict)."""
    if isinstance(get, dict):
        fast = _fast_start(get)
        if fast is not None:
            return fast
    values = {}
    for name in _START_FIELDS:
        label = f"{where}.{name}"
        if isinstance(get, dict):
            if name not in get:
                if name == "level":  # as a per-rig run start: a start without it is a pack's
                    values[name] = "pack"
                    continue
                raise DecodeError(f"missing field `{label}`")
            raw = get[name]
        else:
            raw = getattr(get, name)
        if name == "slot":
            values[name] = _slot_number(label, raw)
        elif name == "rig":
            if type(raw) is not str:
                raise DecodeError(f"bad `{label}`: expected a string, got {_show(raw)}")
            try:
                values[name] = validate_rig(raw)
            except ValueError as exc:
                raise DecodeError(f"bad `{label}`: {exc}") from None
        elif name == "run_id":
            values[name] = _check_run_id(label, raw)
        elif name == "dataset":
            values[name] = _check_dataset(label, raw)
        elif name == "samples":
            values[name] = _uint64(label, raw)
        elif name == "sample_period_s":
            values[name] = _check_period(label, raw)
        elif name == "initial_soc":
            values[name] = _check_initial_soc(label, raw)
        else:
            values[name] = _check_level(label, raw)
    return values


def _column(name: str, value: Any, dtype: np.dtype) -> np.ndarray:
    """``value`` as a 1-d array of ``dtype`` (not copied when it already is one)."""
    if isinstance(value, np.ndarray) and value.dtype == dtype and value.ndim == 1:
        return value
    try:
        arr = np.asarray(value)
    except (TypeError, ValueError) as exc:
        raise DecodeError(f"bad `{name}`: not an array ({exc})") from None
    if arr.ndim != 1:
        raise DecodeError(f"bad `{name}`: expected a 1-d column, got shape {arr.shape}")
    if arr.size == 0:
        return np.zeros(0, dtype=dtype)
    kind = arr.dtype.kind
    if dtype.kind == "f":
        if kind not in "iuf":
            raise DecodeError(f"bad `{name}`: expected numbers, got dtype {arr.dtype}")
        return arr.astype(dtype)
    if kind not in "iu":
        raise DecodeError(f"bad `{name}`: expected unsigned integers, got dtype {arr.dtype}")
    top = np.iinfo(dtype).max
    lo, hi = arr.min(), arr.max()
    if lo < 0 or hi > top:
        bad = lo if lo < 0 else hi
        raise DecodeError(f"bad `{name}`: {bad} outside [0, {top}]")
    return arr.astype(dtype)


def _distinct_slots(slot: np.ndarray) -> np.ndarray:
    """(n,) bool: the rows whose slot appears on no other row (which of two rows of one slot
    is right cannot be told: both are invalid)."""
    n = slot.size
    if n < 2:
        return np.ones(n, dtype=bool)
    top = int(slot.max())
    if top < _DENSE_SLOTS_PER_ROW * n + 1024:
        counts = np.bincount(slot)
        if counts.max() <= 1:
            return np.ones(n, dtype=bool)
        return counts[slot] == 1
    _, inverse, counts = np.unique(slot, return_inverse=True, return_counts=True)
    return counts[inverse] == 1


def _set_repeated(msg, distinct: np.ndarray) -> None:
    object.__setattr__(msg, "n_repeated", int(distinct.size - np.count_nonzero(distinct)))


def _in_range(x: np.ndarray, bounds: tuple[float, float]) -> np.ndarray:
    lo, hi = bounds
    return (x >= lo) & (x <= hi)  # NaN compares false: invalid


def _columns(msg, spec: tuple[tuple[str, np.dtype], ...]) -> int:
    """Normalise the columns of a batch dataclass in place; returns its row count."""
    n = None
    for name, dtype in spec:
        col = _column(name, getattr(msg, name), dtype)
        object.__setattr__(msg, name, col)
        if n is None:
            n = col.size
            if n > MAX_BATCH_ROWS:
                raise DecodeError(f"bad `{name}`: {n} rows exceed {MAX_BATCH_ROWS}")
        elif col.size != n:
            raise DecodeError(f"bad `{name}`: {col.size} rows, `{spec[0][0]}` has {n}")
    return n or 0


def _set_valid(msg, valid: np.ndarray) -> None:
    object.__setattr__(msg, "valid", valid)
    object.__setattr__(msg, "n_invalid", int(valid.size - np.count_nonzero(valid)))


_MEASUREMENT_COLUMNS = (
    ("slot", _U4),
    ("sample", _U8),
    ("time_s", _F8),
    ("current_A", _F8),
    ("voltage_V", _F8),
    ("temperature_C", _F8),
)
_ESTIMATE_COLUMNS = (("slot", _U4), ("sample", _U8), ("time_s", _F8), ("soc", _F8))


@dataclass(frozen=True, slots=True, eq=False)
class MeasurementBatch:
    """gateway → estimator: one sample of each of ``n`` rigs, their run starts and ends.

    Columns (n,): ``slot`` uint32, ``sample`` uint64 (the rig's sample counter), ``time_s``
    [s] since the rig's run start, ``current_A`` [A] (+ = discharge), ``voltage_V`` [V],
    ``temperature_C`` [°C], float64. ``starts`` are applied before the rows, ``ends`` (slots)
    after them. ``valid`` (n,) bool: the rows whose values pass the per-rig measurement rules;
    ``n_invalid``: the others (computed, not sent). Arrays given are used as they are when
    already of the wire dtype (a decoded message's columns are read-only views of the payload).
    """

    TYPE: ClassVar[str] = "measurement_batch"
    seq: int
    slot: np.ndarray
    sample: np.ndarray
    time_s: np.ndarray
    current_A: np.ndarray
    voltage_V: np.ndarray
    temperature_C: np.ndarray
    starts: tuple[BatchStart, ...] = ()
    ends: tuple[int, ...] = ()
    valid: np.ndarray = field(init=False, repr=False)
    n_invalid: int = field(init=False)
    n_repeated: int = field(init=False, repr=False)  # rows whose slot is on another row too

    def __post_init__(self) -> None:
        object.__setattr__(self, "seq", _uint64("seq", self.seq))
        _columns(self, _MEASUREMENT_COLUMNS)
        distinct = _distinct_slots(self.slot)
        _set_repeated(self, distinct)
        starts = tuple(self.starts)
        if len(starts) > MAX_BATCH_ROWS:
            raise DecodeError(f"bad `starts`: {len(starts)} entries exceed {MAX_BATCH_ROWS}")
        seen: set[int] = set()
        for k, st in enumerate(starts):
            if not isinstance(st, BatchStart):
                raise DecodeError(f"bad `starts[{k}]`: expected a BatchStart, got {_show(st)}")
            if st.slot in seen:
                raise DecodeError(f"bad `starts[{k}].slot`: {st.slot} starts twice")
            seen.add(st.slot)
        object.__setattr__(self, "starts", starts)
        object.__setattr__(self, "ends", _check_ends(self.ends))
        _set_valid(
            self,
            distinct
            & _in_range(self.time_s, TIME_RANGE_S)
            & _in_range(self.current_A, CURRENT_RANGE_A)
            & _in_range(self.voltage_V, VOLTAGE_RANGE_V)
            & _in_range(self.temperature_C, TEMPERATURE_RANGE_C),
        )

    def __len__(self) -> int:
        return self.slot.size


def _check_ends(ends: Any) -> tuple[int, ...]:
    if isinstance(ends, np.ndarray):
        ends = ends.tolist()
    if not isinstance(ends, list | tuple):
        raise DecodeError(f"bad `ends`: expected an array of slots, got {_show(ends)}")
    if len(ends) > MAX_BATCH_ROWS:
        raise DecodeError(f"bad `ends`: {len(ends)} entries exceed {MAX_BATCH_ROWS}")
    out = tuple(_slot_number(f"ends[{k}]", v) for k, v in enumerate(ends))
    if len(set(out)) != len(out):
        seen: set[int] = set()
        for k, v in enumerate(out):
            if v in seen:
                raise DecodeError(f"bad `ends[{k}]`: slot {v} ends twice")
            seen.add(v)
    return out


@dataclass(frozen=True, slots=True, eq=False)
class EstimateBatch:
    """estimator → gateway: the answers to measurement batch ``seq``.

    Columns (n,), one row per answered row of the request, in its order: ``slot`` uint32,
    ``sample`` uint64, ``time_s`` [s] (the measurement's), ``soc`` (the estimate, fraction)
    float64. ``model``: the model id; ``compute_us``: the stepping time of the whole batch
    [µs]; ``dropped``: rows of the request not answered. ``valid`` (n,) bool: the rows whose
    ``time_s`` and ``soc`` pass the per-rig estimate rules; ``n_invalid``: the others.
    """

    TYPE: ClassVar[str] = "estimate_batch"
    seq: int
    model: str
    compute_us: float
    slot: np.ndarray
    sample: np.ndarray
    time_s: np.ndarray
    soc: np.ndarray
    dropped: int = 0
    valid: np.ndarray = field(init=False, repr=False)
    n_invalid: int = field(init=False)
    n_repeated: int = field(init=False, repr=False)  # rows whose slot is on another row too

    def __post_init__(self) -> None:
        object.__setattr__(self, "seq", _uint64("seq", self.seq))
        object.__setattr__(self, "model", _check_model("model", self.model))
        object.__setattr__(self, "compute_us", _check_compute("compute_us", self.compute_us))
        object.__setattr__(self, "dropped", _uint64("dropped", self.dropped))
        _columns(self, _ESTIMATE_COLUMNS)
        distinct = _distinct_slots(self.slot)
        _set_repeated(self, distinct)
        _set_valid(
            self,
            distinct
            & _in_range(self.time_s, TIME_RANGE_S)
            & _in_range(self.soc, SOC_ESTIMATE_RANGE),
        )

    def __len__(self) -> int:
        return self.slot.size


# --- encode ------------------------------------------------------------------------------------


def _start_map(st: BatchStart) -> dict[str, Any]:
    return {name: getattr(st, name) for name in _START_FIELDS}


def encode_batch(msg: MeasurementBatch | EstimateBatch) -> bytes:
    """msgpack bytes of a batch message (the key order of docs/fleet.md's tables; ``starts``
    and ``ends`` only when not empty). ``DecodeError`` if it would exceed
    :data:`MAX_BATCH_BYTES`, or if a slot is on more than one row (the rest of the structure
    was checked when ``msg`` was built)."""
    if getattr(msg, "n_repeated", 0):
        slots, counts = np.unique(msg.slot, return_counts=True)
        raise DecodeError(f"bad `slot`: {int(slots[counts > 1][0])} appears on more than one row")
    if isinstance(msg, MeasurementBatch):
        d: dict[str, Any] = {"v": SCHEMA_VERSION, "type": msg.TYPE, "seq": msg.seq}
        if msg.starts:
            d["starts"] = [_start_map(st) for st in msg.starts]
        if msg.ends:
            d["ends"] = list(msg.ends)
        for name, _dtype in _MEASUREMENT_COLUMNS:
            d[name] = memoryview(np.ascontiguousarray(getattr(msg, name)))
    elif isinstance(msg, EstimateBatch):
        d = {
            "v": SCHEMA_VERSION,
            "type": msg.TYPE,
            "seq": msg.seq,
            "model": msg.model,
            "compute_us": msg.compute_us,
        }
        for name, _dtype in _ESTIMATE_COLUMNS:
            d[name] = memoryview(np.ascontiguousarray(getattr(msg, name)))
        d["dropped"] = msg.dropped
    else:
        raise TypeError(f"not a batch message: {_show(msg)}")
    data = msgpack.packb(d)
    if len(data) > MAX_BATCH_BYTES:
        raise DecodeError(f"message of {len(data)} bytes exceeds {MAX_BATCH_BYTES}")
    return data


# --- decode ------------------------------------------------------------------------------------


def _unpack(data: Any, tag: str) -> dict:
    try:
        size = len(data)
    except TypeError:
        raise DecodeError(f"expected bytes, got {type(data).__name__}") from None
    if size > MAX_BATCH_BYTES:
        raise DecodeError(f"payload of {size} bytes exceeds {MAX_BATCH_BYTES}")
    obj = unpack_map(data)
    if obj["type"] != tag or type(obj["type"]) is not str:
        raise DecodeError(f"bad `type`: expected {tag!r}, got {_show(obj['type'])}")
    return obj


def _field(obj: dict, name: str, tag: str) -> Any:
    try:
        return obj[name]
    except KeyError:
        raise DecodeError(f"missing field `{name}` in {tag} message") from None


def _bin_columns(obj: dict, spec, tag: str) -> dict[str, np.ndarray]:
    """The columns of ``spec`` read from their ``bin`` values (zero-copy views)."""
    out = {}
    first = None
    for name, dtype in spec:
        raw = _field(obj, name, tag)
        if type(raw) is not bytes:
            raise DecodeError(
                f"bad `{name}`: expected a msgpack bin of little-endian {dtype.str}, "
                f"got {type(raw).__name__}"
            )
        size = dtype.itemsize
        if len(raw) % size:
            raise DecodeError(
                f"bad `{name}`: {len(raw)} bytes is not a multiple of {size} ({dtype.str})"
            )
        n = len(raw) // size
        if first is None:
            first = (name, n)
            if n > MAX_BATCH_ROWS:
                raise DecodeError(f"bad `{name}`: {n} rows exceed {MAX_BATCH_ROWS}")
        elif n != first[1]:
            raise DecodeError(f"bad `{name}`: {n} rows, `{first[0]}` has {first[1]}")
        out[name] = np.frombuffer(raw, dtype=dtype)
    return out


def decode_measurement_batch(data: bytes | bytearray | memoryview) -> MeasurementBatch:
    """A ``measurement_batch`` payload as a :class:`MeasurementBatch` (``DecodeError``
    naming the field for a structural fault; bad row values only clear their ``valid``)."""
    tag = MeasurementBatch.TYPE
    obj = _unpack(data, tag)
    seq = _field(obj, "seq", tag)
    starts_raw = obj.get("starts", [])
    if type(starts_raw) is not list:
        raise DecodeError(f"bad `starts`: expected an array of maps, got {_show(starts_raw)}")
    if len(starts_raw) > MAX_BATCH_ROWS:
        raise DecodeError(f"bad `starts`: {len(starts_raw)} entries exceed {MAX_BATCH_ROWS}")
    starts = []
    for k, entry in enumerate(starts_raw):
        if type(entry) is not dict:
            raise DecodeError(f"bad `starts[{k}]`: expected a map, got {_show(entry)}")
        starts.append(BatchStart._checked(_check_start(entry, f"starts[{k}]")))
    ends = obj.get("ends", [])
    if type(ends) is not list:
        raise DecodeError(f"bad `ends`: expected an array of slots, got {_show(ends)}")
    cols = _bin_columns(obj, _MEASUREMENT_COLUMNS, tag)
    return MeasurementBatch(seq=seq, starts=tuple(starts), ends=tuple(ends), **cols)


def decode_estimate_batch(data: bytes | bytearray | memoryview) -> EstimateBatch:
    """An ``estimate_batch`` payload as an :class:`EstimateBatch` (``DecodeError`` naming the
    field for a structural fault; bad row values only clear their ``valid``)."""
    tag = EstimateBatch.TYPE
    obj = _unpack(data, tag)
    scalars = {name: _field(obj, name, tag) for name in ("seq", "model", "compute_us", "dropped")}
    cols = _bin_columns(obj, _ESTIMATE_COLUMNS, tag)
    return EstimateBatch(**scalars, **cols)
