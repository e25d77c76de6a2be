"""The evaluator's bookkeeping: samples that arrive before their run's start are not lost."""

import numpy as np
import pytest

from codec.messages import Estimate, Reference, RunControl, encode
from nodes.evaluator.peer import EARLY_S, Collector


def _start(c, run_id, t, samples=3, event="start"):
    c.on_run(
        encode(
            RunControl(
                seq=0,
                event=event,
                run_id=run_id,
                dataset="test_b",
                samples=samples,
                sample_period_s=0.1,
                initial_soc=0.6,
            )
        ),
        t,
    )


def _est(c, seq, t, soc=0.5):
    c.on_estimate(
        encode(Estimate(seq=seq, time_s=0.1 * (seq + 1), soc=soc, model="m", compute_us=1.0)), t
    )


def test_estimate_before_the_first_start_goes_to_that_run():
    c = Collector()
    _est(c, 0, 10.0)
    assert c.current is None and c.orphans == 0
    _start(c, "r1", 10.01)
    assert c.current["est_soc"][0] == 0.5 and c.orphans == 0


def test_estimate_of_the_next_run_while_the_last_one_is_still_open():
    c = Collector()
    _start(c, "r1", 0.0)
    for seq in range(3):
        _est(c, seq, 1.0, soc=0.7)
    _start(c, "r1", 1.5, event="end")
    # the next run's first estimate arrives before its start, the ended run still current
    _est(c, 0, 2.0, soc=0.4)
    assert c.current.duplicates == 0
    _start(c, "r2", 2.1)
    done = c.take_finished(2.2, stopping=False)
    assert [st.run_id for st in done] == ["r1"]
    assert list(done[0]["est_soc"]) == [0.7, 0.7, 0.7]
    assert c.current.run_id == "r2" and c.current["est_soc"][0] == 0.4
    assert np.isnan(c.current["est_soc"][1])


def test_an_end_with_fewer_samples_closes_the_run_as_stopped_at_what_was_sent():
    c = Collector()
    _start(c, "r1", 0.0, samples=10)
    for seq in range(4):
        _est(c, seq, 1.0)
    _start(c, "r1", 1.5, samples=4, event="end")  # its plant stopped after 4 of 10
    [st] = c.take_finished(1.6, stopping=False)  # every estimate of the 4 is in
    assert st.samples == 4 and st["est_soc"].size == 4 and np.isfinite(st["est_soc"]).all()
    assert st.aborted == "its plant stopped after 4 of 10 samples"
    _start(c, "r2", 2.0, samples=10)
    _start(c, "r2", 3.0, samples=10, event="end")
    assert c.current.samples == 10 and c.current.aborted is None


def test_a_run_cut_short_by_the_evaluators_stop_is_scored_on_what_came():
    c = Collector()
    _start(c, "r1", 0.0, samples=10)
    for seq in range(3):
        _est(c, seq, 1.0)
    [st] = c.take_finished(1.5, stopping=True)
    assert st.samples == 3 and np.isfinite(st["est_soc"]).all()
    assert st.aborted == "the evaluator stopped during the run, at sample 3 of 10"


def test_stale_or_out_of_range_early_samples_are_orphans():
    c = Collector()
    _est(c, 0, 0.0)
    _est(c, 7, 5.0)
    c.on_reference(encode(Reference(seq=1, time_s=0.2, soc=0.6, current_true_A=1.0)), 5.0)
    _start(c, "r1", EARLY_S + 1.0)
    assert c.orphans == 2  # the first is too old, seq 7 beyond the 3 samples
    assert c.current["ref_soc"][1] == 0.6
    # a real duplicate inside an open run is still a duplicate
    _est(c, 2, 5.1)
    _est(c, 2, 5.2)
    assert c.current.duplicates == 1


def test_latency_is_never_negative_and_missing_stays_missing():
    from nodes.evaluator.peer import latency_of

    lat = latency_of(np.array([1.0005, 2.0, np.nan]), np.array([1.0, 2.0001, 3.0]))
    assert lat[0] == pytest.approx(0.5) and lat[1] == 0.0 and np.isnan(lat[2])


@pytest.mark.timeout(30)
def test_the_malloc_threshold_is_fixed_where_the_c_library_is_glibc():
    import platform

    from nodes.runtime import fixed_malloc_threshold

    assert fixed_malloc_threshold() is (platform.libc_ver()[0] == "glibc")
