"""Batch stepping (nodes.estimator.batch): many rigs at once, bit for bit each rig alone.

- numpy's tanh gives an element the same bits in any array; the scalar NARX step is the
  fixed-order arithmetic the batch reproduces;
- NarxBatch against one NarxEstimator per rig, compared on the float64 bits every tick: the
  shipped pack and cell models and random architectures (temperature input, dt-weighted
  current, deeper delays, one or two moving averages), fleets of 50+ rigs with different
  start SOCs, rigs added, reset and freed mid-way (slot reuse), a subset stepping each tick in
  shuffled order, non-finite inputs and dt ≤ 0, runs long enough for the rings to wrap (alone,
  and many rows at once);
- the exact ring re-sums equal math.fsum wherever they are certified, also on adversarial
  values (ties, cancellation, subnormals); the others go to math.fsum;
- ScalarBatch (coulomb, ekf); slots reused, capacity following the peak; errors.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from nodes.estimator import batch as batch_mod
from nodes.estimator import make_estimator, narx
from nodes.estimator.artifact import save_model
from nodes.estimator.batch import (
    BatchStepper,
    NarxBatch,
    ScalarBatch,
    block_sum_add,
    block_sum_round,
    make_batch,
)
from nodes.estimator.narx import (
    NarxArchitecture,
    NarxEstimator,
    NarxModel,
    layout_architecture,
)

pytestmark = pytest.mark.timeout(180)


def bits(x) -> np.ndarray:
    return np.ascontiguousarray(np.asarray(x, dtype=np.float64)).view(np.uint64)


def assert_same_bits(got, want, what: str = "") -> None:
    g, w = bits(got), bits(want)
    if not np.array_equal(g, w):
        k = int(np.flatnonzero(g != w)[0]) if g.shape == w.shape else -1
        raise AssertionError(f"{what}: row {k} differs: {np.asarray(got)[k]!r} vs {want[k]!r}")


# --- models ------------------------------------------------------------------------------------

_RANGES = {
    "current_A": (-100.0, 100.0),
    "voltage_V": (45.0, 58.0),
    "current_avg_A": (-50.0, 60.0),
    "voltage_avg_V": (46.0, 57.0),
    "temperature_C": (10.0, 50.0),
}


def random_model(arch: NarxArchitecture, seed: int) -> NarxModel:
    """A small random pack-level network with a contracting loop."""
    rng = np.random.default_rng(seed)
    h, r = arch.hidden, arch.n_regressors
    W1 = rng.normal(0.0, 0.4, (h, r))
    W1[:, -len(arch.output_delays) :] = 0.2
    return NarxModel(
        arch=arch,
        x_min=[_RANGES[s][0] for s in arch.inputs],
        x_max=[_RANGES[s][1] for s in arch.inputs],
        y_min=0.1,
        y_max=0.95,
        W1=W1,
        b1=rng.normal(0.0, 0.2, h),
        W2=rng.normal(0.0, 0.5, h),
        b2=0.05,
    )


RANDOM_ARCHS = {
    "layout1-temperature-dt": dataclasses.replace(
        layout_architecture(1, temperature=True), current_input="dt-weighted", sample_period_s=0.5
    ),
    "layout2-temperature-window23": layout_architecture(2, temperature=True, average_window=23),
    "layout2-dt-window500": dataclasses.replace(
        layout_architecture(2, temperature=True), current_input="dt-weighted"
    ),
    "deep-delays-one-average": NarxArchitecture(
        layout=2,
        inputs=("current_A", "voltage_avg_V", "temperature_C"),
        input_delays=(0, 2, 3),
        output_delays=(1, 3),
        hidden=5,
        average_window=9,
        current_input="dt-weighted",
        sample_period_s=1.0,
    ),
    "no-delay-0-current-average": NarxArchitecture(
        layout=1,
        inputs=("voltage_V", "current_avg_A"),
        input_delays=(1,),
        output_delays=(2,),
        hidden=3,
        average_window=4,
    ),
}


# --- a fleet driven through a batch and through one scalar estimator per rig -------------------


class Fleet:
    """Rigs served by ``batch`` and, each alone, by a scalar estimator from ``make()``."""

    def __init__(self, batch: BatchStepper, make, seed: int, level: str = "pack") -> None:
        self.batch, self.make = batch, make
        self.rng = np.random.default_rng(seed)
        self.split = np.random.default_rng(seed + 1)  # which rows are stepped alone (step_row)
        self.level = level
        self.rigs: dict[int, object] = {}  # slot -> scalar estimator
        self.lockstep: set[int] = set()  # slots stepped every tick with good inputs
        self.peak = 0  # slots handed out: the peak number of rigs at once
        self.reused = 0
        self.held_rows = 0

    def add(self, lockstep: bool = False) -> int:
        soc0 = float(self.rng.uniform(0.05, 0.95))
        slot = self.batch.add(soc0)
        assert slot not in self.rigs
        if slot < self.peak:
            self.reused += 1
        est = self.make()
        est.reset(soc0)
        self.rigs[slot] = est
        if lockstep:
            self.lockstep.add(slot)
        self.peak = max(self.peak, slot + 1)
        assert self.batch.soc(slot) == soc0
        return slot

    def free(self, slot: int) -> None:
        self.batch.free(slot)
        del self.rigs[slot]
        self.lockstep.discard(slot)

    def reset(self, slot: int) -> None:
        soc0 = float(self.rng.uniform(0.05, 0.95))
        self.batch.reset(slot, soc0)
        self.rigs[slot].reset(soc0)

    def inputs(self, n: int):
        rng = self.rng
        if self.level == "cell":
            i, v = rng.normal(0.5, 2.0, n), rng.uniform(3.0, 4.2, n)
        else:
            i, v = rng.normal(5.0, 30.0, n), rng.uniform(44.0, 56.0, n)
        return i, v, rng.uniform(5.0, 45.0, n), rng.uniform(0.05, 1.2, n)

    def tick(self, p_step: float = 0.7, p_bad: float = 0.04) -> None:
        rng = self.rng
        others = [s for s in self.rigs if s not in self.lockstep]
        chosen = sorted(self.lockstep) + [s for s in others if rng.random() < p_step]
        slots = np.array(chosen, dtype=np.int64)
        rng.shuffle(slots)
        n = slots.size
        i, v, t, dt = self.inputs(n)
        for k in range(n):
            if slots[k] in self.lockstep or rng.random() >= p_bad:
                continue
            which = int(rng.integers(4))
            bad = [math.nan, math.inf, -math.inf] + ([0.0, -0.1] if which == 3 else [])
            (i, v, t, dt)[which][k] = bad[int(rng.integers(len(bad)))]
            self.held_rows += 1
        # about a third of the other rows are stepped alone, by step_row, the rest (and the
        # lockstep rigs, whose rings wrap together) as one batch: a rig goes back and forth
        # between the two paths
        alone = (self.split.random(n) < 0.3) & ~np.isin(slots, list(self.lockstep))
        got = np.empty(n)
        got[~alone] = self.batch.step(slots[~alone], i[~alone], v[~alone], t[~alone], dt[~alone])
        for k in np.flatnonzero(alone).tolist():
            got[k] = self.batch.step_row(int(slots[k]), i[k], v[k], t[k], dt[k])
        want = np.array(
            [
                self.rigs[s].step(a, b, c, d)
                for s, a, b, c, d in zip(
                    slots.tolist(), i.tolist(), v.tolist(), t.tolist(), dt.tolist(), strict=True
                )
            ]
        )
        assert got.shape == (n,) and got.dtype == np.float64
        assert_same_bits(got, want, f"{self.batch.model_id}")
        for s, w in zip(slots.tolist()[:3], want.tolist()[:3], strict=True):
            assert bits(self.batch.soc(s)) == bits(w)


def run_fleet(batch, make, *, seed, ticks, n_rigs=56, lockstep=12, level="pack") -> Fleet:
    """``n_rigs`` rigs (``lockstep`` of them stepped every tick from tick 0, the others joining,
    leaving and being reset at random), compared bit for bit every tick."""
    fleet = Fleet(batch, make, seed, level)
    for _ in range(lockstep):
        fleet.add(lockstep=True)
    for _ in range((n_rigs - lockstep) // 2):
        fleet.add()
    rng = fleet.rng
    for k in range(ticks):
        if len(fleet.rigs) < n_rigs and rng.random() < 0.1:
            fleet.add()
        others = [s for s in fleet.rigs if s not in fleet.lockstep]
        if others and k > ticks // 4 and rng.random() < 0.03:
            fleet.free(int(rng.choice(others)))
        if others and rng.random() < 0.01:
            fleet.reset(int(rng.choice(others)))
        fleet.tick()
    assert len(batch) == len(fleet.rigs)
    return fleet


@pytest.fixture
def wraps(monkeypatch) -> list[tuple[int, int]]:
    """(rows, rows not certified) of every ring re-sum, one call per averaged series."""
    calls: list[tuple[int, int]] = []
    real = batch_mod.block_sum_round

    def spy(hi, lo, mag, n_terms):
        sums, certified = real(hi, lo, mag, n_terms)
        calls.append((certified.size, int((~certified).sum())))
        return sums, certified

    monkeypatch.setattr(batch_mod, "block_sum_round", spy)
    return calls


# --- the arithmetic the batch relies on --------------------------------------------------------


def test_numpy_tanh_gives_an_element_the_same_bits_in_any_array():
    rng = np.random.default_rng(7)
    x = np.concatenate([rng.normal(0, 3, 20_000), rng.normal(0, 0.01, 5000), [0.0, -0.0, 30.0]])
    long = np.tanh(x)
    assert_same_bits([np.tanh(np.array([e]))[0] for e in x[:3000]], long[:3000], "1-element")
    assert_same_bits([float(np.tanh(e)) for e in x[:3000].tolist()], long[:3000], "scalar")
    small = np.concatenate([np.tanh(x[k : k + 6].tolist()) for k in range(0, 6000, 6)])
    assert_same_bits(small, long[:6000], "6-element lists")
    assert_same_bits(np.tanh(x[1::3]), long[1::3], "strided")
    assert_same_bits(np.tanh(x[:24_000].reshape(6, -1)).ravel(), long[:24_000], "2-d")


@pytest.mark.parametrize("spec", ["layout1", "layout2", "lg_hg2_layout1", "lg_hg2_layout2"])
def test_scalar_step_is_the_fixed_order_arithmetic(spec):
    """NarxEstimator.step: sums in index order from 0.0, then the bias; numpy's tanh."""
    est = make_estimator(spec)
    W1, b1, W2 = est.model.W1.tolist(), est.model.b1.tolist(), est.model.W2.tolist()
    b2 = est.model.b2

    def forward(z) -> float:
        pre = []
        for row, b in zip(W1, b1, strict=True):
            a = 0.0
            for w, x in zip(row, z, strict=True):
                a += w * x
            pre.append(a + b)
        out = 0.0
        for h, w in zip(np.tanh(pre).tolist(), W2, strict=True):
            out += h * w
        return out + b2

    rng = np.random.default_rng(3)
    est.reset(0.6)
    cell = est.level == "cell"
    for _ in range(700):
        yh = list(est._yhist)
        soc = est.step(
            float(rng.normal(0.5, 2.0) if cell else rng.normal(5.0, 30.0)),
            float(rng.uniform(3.0, 4.2) if cell else rng.uniform(44.0, 56.0)),
            float(rng.uniform(5.0, 45.0)),
            float(rng.uniform(0.5, 1.1)),
        )
        z = est._z.tolist()
        assert z[-len(est.model.arch.output_delays) :] == [
            yh[d - 1] for d in est.model.arch.output_delays
        ]
        ys = forward(z)
        assert bits(est._yhist[0]) == bits(ys)
        assert soc == (ys + 1.0) * ((est._ymax - est._ymin) / 2.0) + est._ymin
        # and the matrix form of the same network agrees to rounding
        assert abs(est.model.forward_scaled(np.array([z]))[0] - ys) < 1e-12


def test_written_out_and_looped_networks_agree(monkeypatch):
    """Wide networks take loops instead of one long expression: the same operations."""
    model = make_estimator("layout2").model
    written = narx._scalar_forward(model)
    monkeypatch.setattr(narx, "_UNROLL_MAX_TERMS", 0)
    looped = narx._scalar_forward(model)
    rng = np.random.default_rng(12)
    for _ in range(500):
        z = rng.uniform(-1.2, 1.2, model.arch.n_regressors).tolist()
        assert bits(written(z)) == bits(looped(z))


# --- NarxBatch against the scalar runtime --------------------------------------------------------


@pytest.mark.parametrize("spec", ["layout1", "layout2", "lg_hg2_layout1", "lg_hg2_layout2"])
def test_narx_batch_of_a_shipped_model_is_bit_identical(spec, wraps):
    proto = make_estimator(spec)
    batch = make_batch(spec)
    assert isinstance(batch, NarxBatch) and isinstance(batch, BatchStepper)
    assert (batch.model_id, batch.level) == (proto.model_id, proto.level)
    fleet = run_fleet(batch, lambda: make_estimator(spec), seed=11, ticks=1150, level=proto.level)
    assert fleet.reused > 0 and fleet.held_rows > 100 and fleet.peak >= 50
    if proto.model.arch.average_window:  # 500-sample rings: the lockstep rigs wrapped twice
        assert any(n >= 12 for n, _ in wraps)  # many rows at once
        assert any(n == 1 for n, _ in wraps)  # alone


@pytest.mark.parametrize("name", list(RANDOM_ARCHS))
def test_narx_batch_of_any_architecture_is_bit_identical(name, wraps):
    arch = RANDOM_ARCHS[name]
    model = random_model(arch, seed=sorted(RANDOM_ARCHS).index(name))
    ticks = 1100 if arch.average_window > 100 else 600  # rigs joining late wrap alone too
    fleet = run_fleet(NarxBatch(model), lambda: NarxEstimator(model), seed=5, ticks=ticks)
    assert fleet.reused > 0 and fleet.held_rows > 50
    if arch.average_window:
        assert any(n >= 12 for n, _ in wraps)
        assert any(n == 1 for n, _ in wraps)


def test_narx_batch_of_a_wide_network_is_bit_identical():
    arch = NarxArchitecture(
        layout=1,
        inputs=("current_A", "voltage_V", "temperature_C"),
        input_delays=tuple(range(90)),
        output_delays=(1,),
        hidden=4,
    )
    assert arch.n_regressors > narx._UNROLL_MAX_TERMS  # the scalar step loops
    model = random_model(arch, seed=3)
    run_fleet(NarxBatch(model), lambda: NarxEstimator(model), seed=8, ticks=150)


def test_a_rejected_row_holds_its_estimate_and_changes_no_state():
    model = random_model(layout_architecture(2, temperature=True, average_window=7), seed=1)
    a, b = NarxBatch(model), NarxBatch(model)
    slots = [a.add(0.3), a.add(0.7)]
    assert [b.add(0.3), b.add(0.7)] == slots
    rng = np.random.default_rng(2)
    for _ in range(20):
        args = (rng.normal(5, 30, 2), rng.uniform(44, 56, 2), rng.uniform(5, 45, 2), [0.1, 0.1])
        a.step(slots, *args)
        b.step(slots, *args)
    held = b.step(slots, [math.nan, 1.0], [50.0, 50.0], [25.0, 25.0], [0.1, 0.0])
    assert held.tolist() == [b.soc(s) for s in slots] == [a.soc(s) for s in slots]
    for k in range(30):  # b saw two rejected rows; from here on the two are the same
        args = (rng.normal(5, 30, 2), rng.uniform(44, 56, 2), rng.uniform(5, 45, 2), 0.1)
        assert_same_bits(b.step(slots, *args), a.step(slots, *args), f"tick {k}")
    assert np.array_equal(a._f, b._f) and np.array_equal(a._ma_buf, b._ma_buf)


def test_a_reset_slot_starts_over_like_a_fresh_estimator():
    batch = make_batch("layout2")
    rng = np.random.default_rng(4)
    s = [batch.add(0.5) for _ in range(3)]
    for _ in range(620):  # past one ring wrap
        batch.step(s, rng.normal(5, 30, 3), rng.uniform(44, 56, 3), 25.0, 0.1)
    batch.reset(s[1], 0.8)
    fresh = make_estimator("layout2")
    fresh.reset(0.8)
    assert batch.soc(s[1]) == 0.8
    for _ in range(30):
        i, v = rng.normal(5, 30, 3), rng.uniform(44, 56, 3)
        got = batch.step(s, i, v, 25.0, 0.1)
        assert bits(got[1]) == bits(fresh.step(float(i[1]), float(v[1]), 25.0, 0.1))


def test_empty_and_scalar_columns():
    batch = make_batch("layout1")
    s = [batch.add(0.5), batch.add(0.6)]
    out = batch.step([], [], [], [], [])
    assert out.shape == (0,) and out.dtype == np.float64
    est = make_estimator("layout1")
    est.reset(0.6)
    got = batch.step(np.array(s[1:], dtype=np.uint32), [12.0], 51.0, 25.0, 0.1)
    assert bits(got[0]) == bits(est.step(12.0, 51.0, 25.0, 0.1))


# --- the exact ring re-sum ---------------------------------------------------------------------


def _fsum_rows(rows) -> np.ndarray:
    return np.array([math.fsum(r) for r in np.asarray(rows).tolist()])


def _adversarial_rows(rng, w: int) -> np.ndarray:
    """Rows of w values (the patterns are built at least 4 long, then cut to w)."""
    n = max(w, 4)
    rows = [
        rng.normal(10.0, 20.0, n),
        np.full(n, 0.1),
        np.full(n, -0.0),
        np.zeros(n),
        np.r_[1.0, np.full(n - 1, 2.0**-53)],  # ties at every step
        np.r_[1.0, 2.0**-53, np.zeros(n - 2)],  # an exact tie: round half to even
        np.r_[1.0 + 2.0**-52, 2.0**-53, np.zeros(n - 2)],
        np.r_[1e16, 1.0, -1e16, np.full(n - 3, 1e-9)],  # cancellation
        np.r_[1e300, -1e300, rng.normal(0, 1e-300, n - 2)],
        rng.normal(0, 1e-310, n),  # subnormal
        np.r_[5e-324, -5e-324, np.full(n - 2, 5e-324)],
        rng.choice([1.0, -1.0], n) * 10.0 ** rng.integers(-30, 30, n),  # mixed magnitudes
        np.r_[2.0**53, np.full(n - 1, 1.0)],
        np.r_[2.0**53, 1.0, np.zeros(n - 2)],
        rng.normal(0, 1, n) + 1e8,
        np.r_[1.0, 2.0**-53, 2.0**-160, np.zeros(n - 3)],  # a near tie
    ]
    base = rng.normal(0, 1, n - 1)
    rows.append(np.r_[base, 1.0 - math.fsum(base)])  # an exact sum near 1 from many terms
    return np.array(rows)[:, :w]


def _block_sums(rows) -> tuple[np.ndarray, np.ndarray]:
    """The rows' values added one column at a time, then rounded: (sums, certified)."""
    rows = np.asarray(rows, dtype=np.float64)
    k, w = rows.shape
    acc = (np.zeros(k), np.zeros(k), np.zeros(k))
    with np.errstate(all="ignore"):
        for j in range(w):
            acc = block_sum_add(*acc, rows[:, j])
    return block_sum_round(*acc, w)


@pytest.mark.parametrize("w", [1, 2, 3, 9, 500])
def test_block_sums_are_fsum_where_certified(w):
    rng = np.random.default_rng(w)
    rows = _adversarial_rows(rng, w)
    sums, certified = _block_sums(rows)
    want = _fsum_rows(rows)
    assert_same_bits(sums[certified], want[certified], "certified")
    # what a rig measures is certified: only ties and near ties are left to math.fsum
    typical = np.concatenate(
        [rng.normal(5.0, 30.0, (400, w)), rng.uniform(44.0, 56.0, (400, w)), np.zeros((5, w))]
    )
    sums, certified = _block_sums(typical)
    assert certified.all()
    assert_same_bits(sums, _fsum_rows(typical), "typical")


def test_a_near_tie_is_left_to_fsum():
    rows = [
        [1.0, 2.0**-53, 0.0],  # a tie, added exactly: rounded to even
        [1.0 + 2.0**-52, 2.0**-53, 0.0],
        [1.0, 2.0**-53, 2.0**-160],  # just above the tie: fl(hi + lo) would round down
        [1.0, 2.0**-60, 0.0],
    ]
    sums, certified = _block_sums(rows)
    assert certified.tolist() == [True, True, False, True]
    want = _fsum_rows(rows)
    assert want[2] == 1.0 + 2.0**-52 and sums[2] == 1.0
    assert_same_bits(sums[certified], want[certified], "certified")


@pytest.mark.parametrize(
    "row",
    [
        [0.0, math.inf, 0.0, 0.0],
        [math.inf, -math.inf, 0.0, 0.0],  # math.fsum: ValueError
        [0.0, 0.0, 0.0, math.nan],
        [1e308, 1e308, 1e308, 1e308],  # math.fsum: OverflowError
        [1e308, 1e308, -1e308, -1e308],
    ],
)
def test_non_finite_and_overflowing_sums_are_not_certified(row):
    _sums, certified = _block_sums([row])
    assert not certified[0]  # left to math.fsum, whatever it does


@settings(
    derandomize=True,
    database=None,
    deadline=None,
    max_examples=300,
    suppress_health_check=[HealthCheck.too_slow],
)
@given(
    st.integers(1, 40).flatmap(
        lambda w: st.lists(
            st.lists(
                st.floats(allow_nan=False, allow_infinity=False, width=64)
                | st.sampled_from([0.0, -0.0, 1.0, 2.0**-53, 2.0**-1074, 1e16, 2.0**53]),
                min_size=w,
                max_size=w,
            ),
            min_size=1,
            max_size=10,
        )
    )
)
def test_block_sums_are_fsum_where_certified_property(rows):
    sums, certified = _block_sums(rows)
    for row, got, ok in zip(rows, sums.tolist(), certified.tolist(), strict=True):
        if ok:
            assert bits(got) == bits(math.fsum(row)), row


def test_rings_of_adversarial_values_are_bit_identical(wraps, monkeypatch):
    """Rigs whose currents and voltages sum to ties, cancel, repeat: each ring re-sum that
    cannot be certified goes to math.fsum, and the estimates stay the scalar ones."""
    row_sums: list[bool] = []  # step_row's re-sums: certified or not
    real = batch_mod._block_sum_round_float

    def spy(hi, lo, mag):
        total = real(hi, lo, mag)
        row_sums.append(total is not None)
        return total

    monkeypatch.setattr(batch_mod, "_block_sum_round_float", spy)
    model = random_model(layout_architecture(2, temperature=True, average_window=9), seed=6)
    rng = np.random.default_rng(6)
    rows = _adversarial_rows(rng, 9)
    rows = rows[np.abs(rows).max(axis=1) < 1e20]  # values the network stays finite on
    n = rows.shape[0]
    batch = NarxBatch(model)
    ests = [NarxEstimator(model) for _ in range(n)]
    slots = []
    for est in ests:
        slots.append(batch.add(0.5))
        est.reset(0.5)
    for k in range(40):
        i, v = rows[:, k % 9], 50.0 + rows[::-1, (k + 4) % 9]
        if k % 2:  # every other tick each rig alone: half the re-sums (every 9 ticks) by step_row
            got = [batch.step_row(s, a, b, 25.0, 0.1) for s, a, b in zip(slots, i, v, strict=True)]
        else:
            got = batch.step(slots, i, v, 25.0, 0.1)
        want = [
            e.step(a, b, 25.0, 0.1) for e, a, b in zip(ests, i.tolist(), v.tolist(), strict=True)
        ]
        assert_same_bits(got, want, f"tick {k}")
    assert sum(bad for _, bad in wraps) > 0  # some went to math.fsum
    assert row_sums.count(False) > 0 and row_sums.count(True) > 0  # by step_row as well


# --- ScalarBatch ---------------------------------------------------------------------------------


@pytest.mark.parametrize("spec", ["coulomb", "ekf"])
@pytest.mark.parametrize("level", ["pack", "cell"])
def test_scalar_batch_of_coulomb_and_ekf_is_bit_identical(spec, level):
    batch = make_batch(spec, level)
    proto = make_estimator(spec, level)
    assert isinstance(batch, ScalarBatch) and isinstance(batch, BatchStepper)
    assert (batch.model_id, batch.level) == (proto.model_id, level)
    fleet = run_fleet(
        batch, lambda: make_estimator(spec, level), seed=9, ticks=250, n_rigs=50, level=level
    )
    assert fleet.reused > 0 and fleet.held_rows > 20


def test_a_scalar_batch_of_a_narx_model_is_the_narx_batch():
    model = random_model(layout_architecture(2, temperature=True, average_window=11), seed=4)
    a, b = NarxBatch(model), ScalarBatch(lambda: NarxEstimator(model))
    rng = np.random.default_rng(8)
    s = [a.add(x) for x in (0.2, 0.5, 0.9)]
    assert [b.add(x) for x in (0.2, 0.5, 0.9)] == s
    for _ in range(60):
        args = (rng.normal(5, 30, 3), rng.uniform(44, 56, 3), rng.uniform(5, 45, 3), 0.1)
        assert_same_bits(a.step(s[::-1], *args), b.step(s[::-1], *args), "narx vs scalar")


# --- slots ---------------------------------------------------------------------------------------


@pytest.mark.parametrize("spec", ["layout2", "coulomb"])
def test_slots_are_reused_and_capacity_follows_the_peak(spec):
    batch = make_batch(spec)
    rng = np.random.default_rng(6)
    live: list[int] = []
    peak = 0
    for k in range(10_000):  # 10,000 rigs come and go, at most 60 at once
        live.append(batch.add(0.5))
        peak = max(peak, len(live))
        if len(live) >= 60 or rng.random() < 0.45:
            batch.free(live.pop(int(rng.integers(len(live)))))
        if k % 50 == 0 and live:
            batch.step(live, 5.0, 50.0, 25.0, 0.1)
        if k == 5000:
            capacity = batch.capacity
    assert len(batch) == len(live) and peak == 60
    assert batch.capacity == capacity <= max(16, 2 * peak)
    assert max(live) < peak  # slot numbers stay below the peak number in use
    if isinstance(batch, NarxBatch):
        assert batch._f.shape[0] == batch._ma_buf.shape[0] == batch.capacity
        assert batch._ma_buf.shape[1:] == (2, 500)


def test_the_lowest_freed_slot_is_reused_first():
    batch = make_batch("layout1")
    s = [batch.add(0.5) for _ in range(6)]
    assert s == list(range(6))
    batch.free(4)
    batch.free(1)
    assert batch.add(0.1) == 1 and batch.add(0.2) == 4 and batch.add(0.3) == 6
    assert len(batch) == 7
    assert batch.soc(4) == 0.2
    batch.reserve(1000)
    assert batch.capacity >= 1000 and batch.add(0.4) == 7


def test_errors_name_the_slot():
    batch = make_batch("layout2")
    s = [batch.add(0.5) for _ in range(4)]
    batch.free(s[2])
    cols = (5.0, 50.0, 25.0, 0.1)
    with pytest.raises(ValueError, match=r"slot 2 is not in use"):
        batch.step([0, 2], *cols)
    for bad in (4, 99, -1):
        with pytest.raises(ValueError, match=rf"slot {bad} is not in use"):
            batch.step([0, bad], *cols)
    with pytest.raises(ValueError, match=r"slot 3 appears more than once"):
        batch.step([3, 0, 3], *cols)
    for call in (batch.free, batch.soc, lambda x: batch.reset(x, 0.5)):
        with pytest.raises(ValueError, match=r"slot 2 is not in use"):
            call(2)
    for other in (batch, make_batch("coulomb")):
        with pytest.raises(ValueError, match=r"slot 9 is not in use"):
            other.step_row(9, *cols)
    with pytest.raises(ValueError, match="slot must be an integer"):
        batch.soc(1.0)
    with pytest.raises(ValueError, match="slot must be an integer"):
        batch.step_row(1.0, *cols)
    with pytest.raises(ValueError, match="slots must be integers"):
        batch.step([0.0, 1.0], *cols)
    with pytest.raises(ValueError, match=r"current_A has shape \(3,\)"):
        batch.step([0, 1], [1.0, 2.0, 3.0], 50.0, 25.0, 0.1)
    with pytest.raises(ValueError, match="initial_soc"):
        batch.add(1.5)
    with pytest.raises(ValueError, match="initial_soc"):
        batch.reset(0, math.nan)
    assert len(batch) == 3 and batch.add(0.5) == 2  # the failed add took no slot
    # nothing was stepped by the rejected calls
    fresh = make_estimator("layout2")
    fresh.reset(0.5)
    assert bits(batch.step([0], 5.0, 50.0, 25.0, 0.1)[0]) == bits(fresh.step(5.0, 50.0, 25.0, 0.1))


def test_make_batch_takes_the_specs_of_make_estimator(tmp_path):
    model = random_model(layout_architecture(1, temperature=True), seed=2)
    path = save_model(model, tmp_path / "m.json")
    b = make_batch(str(path))
    assert isinstance(b, NarxBatch) and b.model_id == model.model_id and b.level == "pack"
    cell = make_batch("lg_hg2_layout2", level="pack")  # a NARX model's level is its own
    assert cell.level == "cell" and cell.model_id == make_estimator("lg_hg2_layout2").model_id
    assert make_batch("coulomb").level == "pack" and make_batch("ekf", "cell").level == "cell"
    with pytest.raises(FileNotFoundError):
        make_batch(str(tmp_path / "missing.json"))
    with pytest.raises(ValueError, match="unknown estimator 'kalman'"):
        make_batch("kalman")
    with pytest.raises(ValueError, match="level must be one of"):
        make_batch("coulomb", "module")


@pytest.mark.parametrize("spec", ["layout2", "coulomb"])
def test_add_many_is_n_adds(spec):
    one, many = make_batch(spec), make_batch(spec)
    for b in (one, many):
        for soc in (0.1, 0.2, 0.3):
            b.add(soc)
        b.free(1)
    socs = [0.5, 0.6, 0.7, 0.8]
    got = many.add_many(socs)
    want = [one.add(s) for s in socs]
    assert got.tolist() == want == [1, 3, 4, 5]
    rng = np.random.default_rng(3)
    slots = np.array([0, 1, 2, 3, 4, 5])
    for _ in range(600):
        cols = [rng.normal(0, 30, 6), 50 + rng.normal(0, 1, 6), np.full(6, 25.0), np.full(6, 0.1)]
        a, b = one.step(slots, *cols), many.step(slots, *cols)
        assert np.array_equal(a.view(np.uint64), b.view(np.uint64))
    with pytest.raises(ValueError, match="initial"):
        many.add_many([0.5, 1.5])
