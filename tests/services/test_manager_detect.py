"""The manager's detectors (services/manager/detect.py) on their own: no Zenoh, no
processes, no sleeping (the wall clock is injected)."""

from __future__ import annotations

import numpy as np
import pytest

from dcmg_model import scenarios
from dcmg_model.model import PlantState, apply_event
from dcmg_model.schema import LineEvent
from services.manager.detect import (LOAD_SETTLE_MAX_TICKS, LOAD_SETTLE_TICKS, LOST_AFTER_S, LOST_AFTER_TICKS,
                                     LOST_GRACE_TICKS, ChangeDetector, LostLinkDetector)

LIVE = {0, 1, 2, 3}


class Clock:
    def __init__(self):
        self.t = 100.0

    def __call__(self):
        return self.t


def _detector():
    clk = Clock()
    d = LostLinkDetector(4, clock=clk)
    d.note_links({1: {0}, 0: {1}}, activation=0)
    return d, clk


def test_a_link_is_lost_after_ten_stale_ticks_and_the_wall_time():
    d, clk = _detector()
    assert d.report(1, 500, [0], LIVE) == set()
    assert d.tick(500 + LOST_AFTER_TICKS - 1, LIVE) == set()  # 9 ticks: not yet
    assert d.tick(500 + LOST_AFTER_TICKS, LIVE) == set()  # 10 ticks, but no wall time has passed
    clk.t += LOST_AFTER_S + 1e-3
    assert d.tick(500 + LOST_AFTER_TICKS, LIVE) == {(1, 0)}
    assert d.lost == {(1, 0)} and d.lost_since[(1, 0)] == 500
    assert d.tick(600, LIVE) == set()  # reported once


def test_a_burst_cleared_in_time_is_not_a_lost_link():
    d, clk = _detector()
    d.report(1, 500, [0], LIVE)
    d.report(1, 500, [0], LIVE)  # the periodic status, same tick, same moment: not a stalled plant
    assert not d.lost
    d.report(1, 503, [], LIVE)  # the burst ends: cleared
    assert not d.stale_since
    clk.t += 1.0
    assert d.tick(520, LIVE) == set()


def test_two_reports_at_one_tick_far_apart_mean_a_stalled_plant():
    d, clk = _detector()
    d.report(1, 600, [0], LIVE)
    clk.t += LOST_AFTER_S + 0.001
    assert d.report(1, 600, [0], LIVE) == {(1, 0)}


def test_absent_peers_and_fresh_links_are_not_lost():
    d, clk = _detector()
    d.report(1, 500, [0], {1, 2, 3})  # DG 0's controller is gone: absent, not a lost link
    clk.t += 1.0
    assert d.tick(600, {1, 2, 3}) == set() and not d.stale_since
    # a link in force for less than LOST_GRACE_TICKS before it went stale (a fresh subscriber)
    d.note_links({1: {0, 2}}, activation=1000, old={1: {0}})
    assert d.link_since[(1, 0)] == 0 and d.link_since[(1, 2)] == 1000  # carried over / new
    d.report(1, 1000 + LOST_GRACE_TICKS - 1, [2], LIVE)
    clk.t += 1.0
    assert d.tick(1200, LIVE) == set()
    d.report(1, 1300, [], LIVE)
    d.report(1, 1000 + LOST_GRACE_TICKS, [2], LIVE)
    clk.t += 1.0
    assert d.tick(1300, LIVE) == {(1, 2)}


def _telemetry(det, st, tick):
    return det.observe(tick, st.loads.Y.tolist(), st.loads.I.tolist(), st.loads.P.tolist(), st.closed.tolist(),
                       st.tripped.tolist(), st.leaving.tolist())


def test_a_ramped_load_is_designed_for_once_steady():
    sc = scenarios.get("paper")
    st = PlantState.initial(sc)
    det = ChangeDetector(sc.grid, st)
    assert _telemetry(det, st, 0) == ""
    I0 = st.loads.I.copy()
    I_end = I0 + 0.5 * np.abs(I0).max() + 1.0
    for k in range(1, 21):  # a 20-tick soft start
        st.loads.I[:] = I0 + (I_end - I0) * k / 20
        assert _telemetry(det, st, k) == "", k
    for k in range(21, 20 + LOAD_SETTLE_TICKS):
        assert _telemetry(det, st, k) == "", k
    why = _telemetry(det, st, 20 + LOAD_SETTLE_TICKS)
    assert "load I" in why and np.allclose(det.ref.loads.I, I_end)  # designed for the end of the ramp
    # a line switched while loads move: at once
    k0 = 100
    st.loads.I[:] = I0
    assert _telemetry(det, st, k0) == ""
    apply_event(sc.grid, st, LineEvent(0.1, "L1", False))
    assert "line" in _telemetry(det, st, k0 + 1)
    # a load that never settles: after LOAD_SETTLE_MAX_TICKS
    k0 = 200
    for k in range(k0 + 1, k0 + LOAD_SETTLE_MAX_TICKS + 5):
        st.loads.I[:] = I_end * (1.0 + 0.3 * ((k % 2) + 1))
        if _telemetry(det, st, k):
            break
    assert k - k0 == LOAD_SETTLE_MAX_TICKS + 1, k - k0
    # settle 0: at once
    st0 = PlantState.initial(sc)
    d0 = ChangeDetector(sc.grid, st0, settle_ticks=0)
    _telemetry(d0, st0, 0)
    st0.loads.I[:] = I_end
    assert _telemetry(d0, st0, 1)
    with pytest.raises(ValueError, match="load_settle_ticks = -1"):
        ChangeDetector(sc.grid, st0, settle_ticks=-1)


def test_a_leaving_dg_triggers_once():
    sc = scenarios.get("paper")
    st = PlantState.initial(sc)
    det = ChangeDetector(sc.grid, st)
    _telemetry(det, st, 0)
    st.leaving[3] = True
    assert _telemetry(det, st, 5) == "DG DG4 leaving"
    st.leaving[3] = False
    st.tripped[3] = True  # its breaker opens once the current is shed: nothing more
    assert _telemetry(det, st, 400) == ""
    assert _telemetry(det, st, 401) == ""  # a repeat


def test_small_load_changes_below_the_threshold_do_not_trigger():
    sc = scenarios.get("paper")
    st = PlantState.initial(sc)
    det = ChangeDetector(sc.grid, st, threshold=0.05, settle_ticks=0)
    _telemetry(det, st, 0)
    st.loads.Y[0] *= 1.01
    assert _telemetry(det, st, 1) == ""
    st.loads.Y[0] *= 1.10
    assert "load Y" in _telemetry(det, st, 2)
