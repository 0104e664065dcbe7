"""The manager's detectors (services/manager/detect.py) on their own: no Zenoh, no
processes, no sleeping (the wall clock is injected).  The change detector reads noisy
readings of a true load (tests/services/test_manager_estimate.py: Plant)."""

from __future__ import annotations

import pytest

from dcmg_model import scenarios
from dcmg_model.equilibrium import Loads
from services.manager.detect import (LOAD_SETTLE_MAX_TICKS, LOAD_WINDOW_TICKS, LOST_AFTER_S, LOST_AFTER_TICKS,
                                     LOST_GRACE_TICKS, ChangeDetector, LostLinkDetector)
from services.manager.estimate import level_slope

from .test_manager_estimate import EVERY, STATED_DELAY, Plant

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


def test_a_link_is_lost_on_a_report_ten_stale_ticks_after_the_first():
    d, clk = _detector()
    assert d.report(1, 500, [0], LIVE) == set()
    clk.t += 1.0  # wall time alone confirms nothing: only a report at a later tick
    assert d.report(1, 500 + LOST_AFTER_TICKS - 1, [0], LIVE) == set()  # 9 ticks: not yet
    assert d.report(1, 500 + LOST_AFTER_TICKS, [0], LIVE) == {(1, 0)}  # the "still stale" report
    assert d.lost == {(1, 0)} and d.lost_since[(1, 0)] == 500
    assert d.report(1, 600, [0], LIVE) == set()  # reported once


def test_a_clearing_report_behind_the_telemetry_does_not_lose_a_flipping_link():
    """A jittered delay around the stale threshold (chaos seed paper-18): the listener's
    reports flip stale / fresh every few ticks; whatever the telemetry's tick when they are
    read, no run of LOST_AFTER_TICKS is ever reported, so the link is not lost."""
    d, clk = _detector()
    for k in range(1000, 1200, 4):
        assert d.report(1, k, [0], LIVE) == set()
        clk.t += 0.2  # the manager's queue far behind
        assert d.report(1, k + 2, [], LIVE) == set()
    assert not d.lost and not d.stale_since


def test_a_burst_cleared_in_time_is_not_a_lost_link():
    d, clk = _detector()
    d.report(1, 500, [0], LIVE)
    d.report(1, 500, [0], LIVE)  # the periodic status, same tick, same moment: not a stalled plant
    assert not d.lost
    d.report(1, 503, [], LIVE)  # the burst ends: cleared
    assert not d.stale_since
    clk.t += 1.0
    assert d.report(1, 520, [], LIVE) == set() and not d.lost


def test_two_reports_at_one_tick_far_apart_mean_a_stalled_plant():
    d, clk = _detector()
    d.report(1, 600, [0], LIVE)
    clk.t += LOST_AFTER_S + 0.001
    assert d.report(1, 600, [0], LIVE) == {(1, 0)}
    d2, clk2 = _detector()  # ... but not at tick 0: the plant has not started
    d2.report(1, 0, [0], LIVE)
    clk2.t += 1.0
    assert d2.report(1, 0, [0], LIVE) == set()


def test_absent_peers_and_fresh_links_are_not_lost():
    d, clk = _detector()
    d.report(1, 500, [0], {1, 2, 3})  # DG 0's controller is gone: absent, not a lost link
    assert d.report(1, 600, [], {1, 2, 3}) == set() and not d.stale_since
    # a link in force for less than LOST_GRACE_TICKS before it went stale (a fresh subscriber)
    d.note_links({1: {0, 2}}, activation=1000, old={1: {0}})
    assert d.link_since[(1, 0)] == 0 and d.link_since[(1, 2)] == 1000  # carried over / new
    d.report(1, 1000 + LOST_GRACE_TICKS - 1, [2], LIVE)
    assert d.report(1, 1200, [2], LIVE) == set()
    d.report(1, 1300, [], LIVE)
    d.report(1, 1000 + LOST_GRACE_TICKS, [2], LIVE)
    assert d.report(1, 1000 + LOST_GRACE_TICKS + LOST_AFTER_TICKS, [2], LIVE) == {(1, 2)}


@pytest.fixture(scope="module")
def paper():
    from services.manager import initial_design

    sc = scenarios.get("paper")
    return sc, initial_design(sc, None)


def _feed(det, plant, n, closed=None, tripped=None, leaving=()):
    g = plant.grid
    out = []
    for _ in range(n):
        k = plant.tick
        why = det.observe(k, plant.sens.measure("V", k, plant.V), plant.sens.measure("I_load", k, plant.loads.current(
            plant.V)), closed if closed is not None else [True] * g.L, tripped if tripped is not None else [False] * g.N,
            leaving)
        plant.tick += EVERY
        if why:
            out.append((k, why))
    return out


def test_a_ramped_load_is_designed_for_once_steady(paper):
    """A soft start (30 % of DG2's load current over 100 ms, a step per tick) is designed for
    once, after its end, within the stated delay; the estimate is that of its end."""
    sc, d0 = paper
    plant = Plant(sc.grid, Loads.nominal(sc.grid), seed=21)
    det = ChangeDetector(sc.grid, d0)
    assert _feed(det, plant, 200) == []
    a0, _ = level_slope(plant.loads, sc.grid.V_ref)
    I0, dI = plant.loads.I[1], 0.3 * a0[1]
    k0 = plant.tick
    trig = []
    while plant.tick < k0 + 100:  # the ramp: the plant's staircase, read every EVERY ticks
        plant.loads.I[1] = I0 + dI * (plant.tick - k0) / 100
        trig += _feed(det, plant, 1)
    plant.loads.I[1] = I0 + dI
    trig += _feed(det, plant, 60)
    assert len(trig) == 1, trig
    k, why = trig[0]
    assert "load at DG2" in why and k0 + 100 <= k <= k0 + 100 + STATED_DELAY, (k - k0, why)
    b = det.estimate.band
    a1, _ = level_slope(plant.loads, sc.grid.V_ref)
    assert b.I_lo[1] <= a1[1] <= b.I_hi[1] and abs(det.estimate.level[1] - a1[1]) < 0.02 * a1[1]


def test_breakers_trigger_at_once_and_a_moving_load_at_the_latest(paper):
    sc, d0 = paper
    plant = Plant(sc.grid, Loads.nominal(sc.grid), seed=22)
    det = ChangeDetector(sc.grid, d0)
    _feed(det, plant, 100)
    a0, _ = level_slope(plant.loads, sc.grid.V_ref)
    closed = [True] * sc.grid.L
    closed[0] = False
    plant.loads.I[2] += 0.3 * a0[2]  # a load moving ...
    out = _feed(det, plant, 3, closed=closed)  # ... while line L1 opens: the line at once
    assert out and out[0][1] == "line L1 opened" and out[0][0] == plant.tick - 3 * EVERY
    closed[0] = True
    _feed(det, plant, 200, closed=closed)
    # a load that never settles (a triangle of +/-30 % every 200 ticks): designed for at the latest
    # LOAD_SETTLE_MAX_TICKS after it began to move
    I0 = plant.loads.I[2]
    k0, trig = plant.tick, []
    while not trig:
        ph = ((plant.tick - k0) % 400) / 200.0
        plant.loads.I[2] = I0 + 0.3 * a0[2] * (ph if ph <= 1 else 2 - ph)
        trig = _feed(det, plant, 1)
        assert plant.tick - k0 <= LOAD_SETTLE_MAX_TICKS + LOAD_WINDOW_TICKS + 2 * EVERY
    assert "load at DG3" in trig[0][1]
    # settle 0: at the first sample beyond the threshold
    p0 = Plant(sc.grid, Loads.nominal(sc.grid), seed=23)
    d_0 = ChangeDetector(sc.grid, d0, settle_ticks=0)
    _feed(d_0, p0, 100)
    p0.loads.I[0] += 0.5 * a0[0]
    k1 = p0.tick
    out = _feed(d_0, p0, 10)
    assert out and out[0][0] - k1 <= LOAD_WINDOW_TICKS, out


def test_a_leaving_dg_triggers_once(paper):
    sc, d0 = paper
    plant = Plant(sc.grid, Loads.nominal(sc.grid), seed=24)
    det = ChangeDetector(sc.grid, d0)
    _feed(det, plant, 50)
    leaving = [False, False, False, True]
    assert _feed(det, plant, 1, leaving=leaving)[0][1] == "DG DG4 leaving"
    tripped = [False, False, False, True]  # its breaker opens once the current is shed: nothing more
    assert _feed(det, plant, 80, tripped=tripped) == []


def test_the_first_telemetry_sets_the_breakers_without_a_trigger(paper):
    """The manager knows no initial state: a DG tripped from the start (plug-and-play) is no
    change; its breaker closing later is."""
    sc, d0 = paper
    plant = Plant(sc.grid, Loads.nominal(sc.grid), seed=25)
    det = ChangeDetector(sc.grid, d0)
    tripped = [False, False, False, True]
    assert _feed(det, plant, 50, tripped=tripped) == [] and det.ready
    assert _feed(det, plant, 1)[0][1] == "DG DG4 joined"


def test_a_lost_link_whose_shares_are_fresh_again_is_restored():
    """Restored links: the listener watches a lost link's shares (Config.watch) and reports
    them fresh; fresh in every report over RESTORE_AFTER_TICKS restores the link, a report
    without it starts over, a peer that is gone is not restored, nor a link not lost."""
    from services.manager.detect import RESTORE_AFTER_TICKS

    d, clk = _detector()
    d.report(1, 500, [0], LIVE)
    assert d.report(1, 520, [0], LIVE) == {(1, 0)}
    assert d.fresh(1, 2000, [0, 3], LIVE) == set()  # (1, 3) is not a lost link: ignored
    assert d.fresh(1, 2000 + RESTORE_AFTER_TICKS - 1, [0], LIVE) == set()
    assert d.fresh(1, 2150, [], LIVE) == set()  # not fresh any more: starts over
    assert d.fresh(1, 2200, [0], LIVE) == set()
    assert d.fresh(1, 2200 + RESTORE_AFTER_TICKS, [0], LIVE - {0}) == set()  # DG 0 gone
    assert d.fresh(1, 2200 + RESTORE_AFTER_TICKS, [0], LIVE) == {(1, 0)}
    assert d.lost == set() and not d.stale_since and not d.fresh_since
    # lost again later: detected as any other
    d.report(1, 3000, [0], LIVE)
    assert d.report(1, 3020, [0], LIVE) == {(1, 0)}
