"""The controller's law path without a Zenoh session (issue 15): the pieces of
services/controller.py (ConfigIntake, PeerLinks, LogBatch, wired by Controller) with fake
publishers and the I/O worker's tasks recorded.  The command of every tick is the
LocalLaw of the config in force: the switch at the activation tick keeps u continuous and
ramps the transfer out, the lead decays and is dropped, a stale peer's term is dropped,
a tripped peer leaves the law, the lockstep wait takes a peer's share from its ring."""

import math
import time

import msgspec
import pytest

from dcmg_model import scenarios
from services import protocol as P
from services.controller import Controller, ConfigIntake, LogBatch, PeerLinks

V = P.SCHEMA_VERSION
H = 1e-3
P_N = 0.7552  # DG 0 of the paper grid [kW]
R = msgspec.structs.replace


class _Pub:
    def __init__(self):
        self.sent = []

    def put(self, b):
        self.sent.append(b)


@pytest.fixture(autouse=True)
def _no_keys(monkeypatch):
    for k in ("DCMG_CONFIG_KEY", "DCMG_CONFIG_KEY_FILE", "DCMG_MANAGER_ID"):
        monkeypatch.delenv(k, raising=False)


def _ctrl(mode: str = "realtime", **kw) -> Controller:
    c = Controller(scenarios.paper(), 0, mode=mode, **kw)
    c.deferred = []
    c.defer = lambda f, *a: c.deferred.append((getattr(f, "__name__", str(f)), a))
    c.pub_share, c.pub_cmd, c.pub_log, c.pub_ack = _Pub(), _Pub(), _Pub(), _Pub()
    c.links.alive.update(range(1, 4))  # the peers' liveliness tokens (PeerLinks.on_liveliness)
    c.links.proven.update(range(1, 4))  # ... and their shares reaching it
    return c


def _law(peers=((1, 0.8), (3, -0.4)), K0=(-2.0, -5.0, -500.0), V_r=48.0, u_s=48.7, I_ref=13.5, lead=None):
    return P.LocalLaw(0, K0, V_r, u_s, I_ref, P_N, H, tuple(P.Peer(j, k) for j, k in peers), lead=lead)


def _cfg(epoch, law, a, stale_ticks=3, v0=None):
    return P.Config(V, epoch, 0, law, a, stale_ticks, v0, "test", "test")


def _meas(c, k, Vk=48.1, I=13.0, mask=0):
    # the stamp lies ahead: a loaded test host never makes a realtime measurement "late"
    c.on_meas(P.Measurement(V, k, k * H, 0, Vk, I, 10.0, mask, time.monotonic_ns() + 10**12), None)


def _shares(c, k, s=None, peers=(1, 2, 3), epoch=1):
    for j in peers:
        c.links.on_share(P.Share(V, k, j, (s or {}).get(j, 17.0 + 0.3 * j + 0.01 * k), epoch))


def _cmds(c):
    return [P.decode(b, P.Command) for b in c.pub_cmd.sent]


def _state(k):
    """A measurement that moves from tick to tick (V, I_t)."""
    return 48.1 + 0.002 * math.sin(0.1 * k), 13.0 + 0.05 * math.cos(0.07 * k)


def test_structure():
    c = _ctrl()
    assert isinstance(c.cfgs, ConfigIntake) and isinstance(c.links, PeerLinks) and isinstance(c.batch, LogBatch)
    assert c.links.lock is c.lock and not hasattr(c, "_prebuild") and not hasattr(c, "_lead")


def _run(c, ticks, share_peers=(1, 2, 3)):
    for k in ticks:
        _shares(c, k, peers=share_peers, epoch=c.epoch or 1)
        _meas(c, k, *_state(k))
    return _cmds(c)


@pytest.mark.parametrize("transfer", ["feedforward", "integrator"])
def test_switch_at_activation_keeps_u_continuous(transfer):
    """Epoch 2 (other gains, references, peers and a lead) from tick a = 50: the command of
    tick a equals what the old law would have commanded (a twin that keeps epoch 1); with
    'feedforward' v_i is reset to 0 and the new law's command plus the ramp d (T - n)/T;
    the ack 'active' and the undeclaration of the old peer are left to the I/O worker."""
    a, T = 50, 20
    old_law = _law()
    new_law = _law(peers=((1, 0.5), (2, 0.3)), K0=(-2.5, -6.0, -600.0), V_r=47.8, u_s=48.2, I_ref=15.0,
                   lead=P.Lead(a, 0.2, -0.3, 1.5, -0.1))
    c, twin = _ctrl(transfer=transfer, transfer_ticks=T), _ctrl()
    for x in (c, twin):
        x.on_config(_cfg(1, old_law, 10, v0=0.004), None)
    c.on_config(_cfg(2, new_law, a), None)
    assert [x.epoch for x in c.pending] == [1, 2] and c.deferred[-1][0] == "prepare"
    got = _run(c, range(10, a + 40))
    ref = _run(twin, range(10, a + 1))
    assert got[0].xi == 0.004 and got[0].epoch == 1  # the first config's v0
    assert [m.u for m in got[:a - 10]] == [m.u for m in ref[:a - 10]]  # the same law before a
    sw = got[a - 10]
    assert sw.tick == a and sw.epoch == 2 and c.counters["switches"] == 2 and c.counters["bumpless"] == 1
    assert sw.u == pytest.approx(ref[a - 10].u, abs=1e-9)  # no step of u at the switch
    assert abs(ref[a - 10].u - new_law.u(*_state(a), ref[a - 10].xi, [0.0, 17.3 + 0.5, 17.6 + 0.5, 0.0],
                                         (), a)) > 0.5  # (without the transfer it would step)
    acks = [a_ for n, a_ in c.deferred if n == "_ack"]
    assert acks and acks[-1][0].epoch == 2 and acks[-1][1:] == (True, a)
    assert [a_ for n, a_ in c.deferred if n == "undeclare"][-1] == ({1, 2},)
    sh = lambda k: [math.nan, 17.3 + 0.01 * k, 17.6 + 0.01 * k, 17.9 + 0.01 * k]  # noqa: E731
    if transfer == "feedforward":
        assert sw.xi == 0.0
        d = sw.u - new_law.u(*_state(a), 0.0, sh(a), (), a)
        for n in range(0, 30):
            m = got[a - 10 + n]
            ramp = d * (T - n) / T if n < T else 0.0
            assert m.u - new_law.u(*_state(a + n), m.xi, sh(a + n), (), a + n) == pytest.approx(ramp, abs=1e-9), n
        assert c.cfgs.law.transfer is None and c.cfgs.base.transfer is None  # over: dropped (settle)
    else:
        assert sw.xi != ref[a - 10].xi and c.cfgs.law.transfer is None
        for n in range(0, 30):
            m = got[a - 10 + n]
            assert m.u == pytest.approx(new_law.u(*_state(a + n), m.xi, sh(a + n), (), a + n), abs=1e-9)
    # the integrator follows the new law's Eq:error (with the lead's V_r + f lead.V)
    for m0, m1 in zip(got[a - 10:-1], got[a - 9:]):
        assert m1.xi == pytest.approx(m0.xi + H * new_law.dv(_state(m0.tick)[0], m0.tick), abs=1e-15)


def test_switch_keeps_the_subscribers_of_a_config_still_pending():
    """Two configs pending (two controllers rejoined in quick succession): epoch 2 (peer 1)
    from tick 20, epoch 3 (peers 1, 2) from tick 30, both offered - and their peers declared -
    before tick 20.  The switch to epoch 2 must not undeclare peer 2: nothing declares it
    again before epoch 3 waits for its shares (lockstep: every tick waited peer_timeout)."""
    c = _ctrl()
    c.on_config(_cfg(1, _law(), 10, v0=0.0), None)
    c.on_config(_cfg(2, _law(peers=((1, 0.8),)), 20), None)
    c.on_config(_cfg(3, _law(peers=((1, 0.8), (2, 0.3))), 30), None)
    _run(c, range(10, 21))
    assert c.epoch == 2 and [x.epoch for x in c.pending] == [3]
    assert [a for n, a in c.deferred if n == "undeclare"][-1] == ({1, 2},)
    _run(c, range(21, 31))
    assert c.epoch == 3 and [a for n, a in c.deferred if n == "undeclare"][-1] == ({1, 2},)


def test_a_pending_config_is_acknowledged_again_with_the_next_measurement():
    """The ack a config's prepare puts can reach no one (a restarted controller's config
    from the query, put before its session knows the plant's ack subscriber: lockstep then
    waited its 2 s ack timeout at the activation tick).  The next measurement answered
    acknowledges every pending config again, once; the one after it does not."""
    c = _ctrl()
    todo = []
    c.defer = lambda f, *a: (todo.append((f, a)), c.deferred.append((getattr(f, "__name__", str(f)), a)))
    c.links.declare = lambda js: None
    c.on_config(_cfg(1, _law(), 10, v0=0.0), None)
    c.on_config(_cfg(2, _law(), 50), None)
    _run(c, [8])  # before any prepare ran: no ack again (epoch 1, the first, switches at once)
    assert [(a[0].epoch, a[1]) for n, a in c.deferred if n == "_ack"] == [(1, True)]
    for f, a in [t for t in todo if t[0].__name__ == "prepare"]:
        f(*a)
    first = [P.decode(b, P.ConfigAck) for b in c.pub_ack.sent]
    assert [(m.epoch, m.active) for m in first] == [(1, False), (2, False)]
    c.deferred.clear()
    _run(c, [9])
    acks = [a for n, a in c.deferred if n == "_ack"]
    assert [(cfg.epoch, act, k) for cfg, act, k in acks] == [(2, False, 8)]  # epoch 2 pending, once
    c.deferred.clear()
    _run(c, [10, 11])
    assert not [a for n, a in c.deferred if n == "_ack"]


def test_switch_from_a_law_with_a_lead_and_a_transfer_left():
    """A second switch while the first one's lead and transfer are still in force: u_old is
    the old law with what is left of them, so u stays continuous again."""
    c, twin = _ctrl(transfer_ticks=40), _ctrl(transfer_ticks=40)
    l1, l2 = _law(), _law(V_r=47.9, I_ref=14.0, lead=P.Lead(30, 0.5, 0.2, -1.0, 0.1))
    l3 = _law(peers=((1, 1.2),), V_r=48.2, I_ref=12.0, lead=P.Lead(45, 0.5, -0.2, 1.0, 0.0))
    for x in (c, twin):
        x.on_config(_cfg(1, l1, 10), None)
        x.on_config(_cfg(2, l2, 30), None)
    c.on_config(_cfg(3, l3, 45), None)
    got, ref = _run(c, range(10, 60)), _run(twin, range(10, 46))
    assert twin.cfgs.law.transfer is not None and twin.cfgs.law.lead is not None  # both in force at 45
    assert got[35].tick == 45 and got[35].epoch == 3
    assert got[35].u == pytest.approx(ref[35].u, abs=1e-9)


def test_stale_peer_term_dropped():
    """A peer whose newest share is more than stale_ticks old has its term dropped (the
    command lists it; the stale set change goes to the status at once, a still stale peer once
    more STALE_CONFIRM_TICKS later); back when it is."""
    c = _ctrl()
    law = _law(peers=((1, 0.8), (2, -0.6), (3, -0.4)))
    c.on_config(_cfg(1, law, 0, stale_ticks=3), None)
    for k in range(0, 40):
        _shares(c, k, peers=(1, 3) if 10 <= k < 30 else (1, 2, 3))
        _meas(c, k, *_state(k))
    got = _cmds(c)
    last2 = lambda k: 9 if 10 <= k < 30 else k  # noqa: E731 (the tick of peer 2's newest share)
    for m in got:
        k = m.tick
        stale = [2] if k - last2(k) > 3 else []
        assert m.stale == stale, k
        sh = [math.nan, 17.3 + 0.01 * k, 17.6 + 0.01 * last2(k), 17.9 + 0.01 * k]
        assert m.u == pytest.approx(law.u(*_state(k), m.xi, sh, stale, k), abs=1e-12), k
    assert c.counters["stale_terms"] == 30 - 13
    texts = [a[0] for n, a in c.deferred if n == "publish_status"]
    # the change at once, "still stale" once STALE_CONFIRM_TICKS later (the manager confirms a
    # lost link on that report's tick), the clearing change
    assert [(s.tick, s.stale_peers, s.text) for s in texts] == [
        (13, [2], "stale change"), (13 + P.STALE_CONFIRM_TICKS, [2], "still stale"), (30, [], "stale change")]


def test_lockstep_waits_for_the_peers_then_drops_a_missing_one():
    """Lockstep: with every share of tick k in, u(k) at the measurement; a share that does
    not come: after peer_timeout u(k) with what is there (the old share while not stale)."""
    c = _ctrl(mode="lockstep", peer_timeout=0.05)
    law = _law(peers=((1, 0.8), (2, -0.6)))
    c.on_config(_cfg(1, law, 0), None)
    for k in range(0, 5):
        _shares(c, k, peers=(1, 2))
        _meas(c, k, *_state(k))
    assert len(_cmds(c)) == 5 and c.counters["peer_timeouts"] == 0
    _shares(c, 5, peers=(1,))  # peer 2's share of tick 5 never comes
    t0 = time.monotonic()
    _meas(c, 5, *_state(5))
    assert time.monotonic() - t0 >= 0.05 and c.counters["peer_timeouts"] == 1
    m = _cmds(c)[-1]
    assert m.tick == 5 and m.stale == []  # share 4 of peer 2 used (not stale yet)
    sh = [math.nan, 17.3 + 0.05, 17.6 + 0.04, 0.0]
    assert m.u == pytest.approx(law.u(*_state(5), m.xi, sh, (), 5), abs=1e-12)


class _Token:
    def __init__(self, j: int, put: bool):
        import zenoh

        self.key_expr = f"dcmg/paper/alive/controller/{j}"
        self.kind = zenoh.SampleKind.PUT if put else zenoh.SampleKind.DELETE


def test_lockstep_waits_only_for_peers_with_a_token():
    """Lockstep (issue 17): a peer whose liveliness token this session does not see - gone,
    or not come yet (restarting) - is not waited for at all; one whose token comes mid-run is
    waited for from its first share on (a share it sent before its route here was complete
    must not hold a tick up for the peer timeout); tick 0 waits for every live peer."""
    c = _ctrl(mode="lockstep", peer_timeout=0.3)
    c.links.alive.clear()
    c.links.proven.clear()
    law = _law(peers=((1, 0.8), (2, -0.6)))
    c.on_config(_cfg(1, law, 0), None)
    c.links.on_liveliness(_Token(1, True))

    def timed(k, peers):
        _shares(c, k, peers=peers)
        t0 = time.monotonic()
        _meas(c, k, *_state(k))
        return time.monotonic() - t0

    assert timed(0, ()) >= 0.3 and c.counters["peer_timeouts"] == 1  # tick 0: peer 1 (live) waited for
    for k in range(1, 3):  # peer 2 has no token: never waited for; peer 1 not proven yet either
        assert timed(k, (1,)) < 0.2, k
    c.links.on_liveliness(_Token(2, True))  # peer 2 comes (back) mid-run
    assert timed(3, ()) < 0.2 and c.counters["peer_timeouts"] == 1  # no share of it yet: not waited for
    for j in (1, 2):  # a share of each through its ring's handler: their sessions reach us
        c.links.handler(j)(_Sample(P.encode(P.Share(V, 3, j, 17.0, 1))))
    assert c.links.proven == {1, 2}
    assert timed(4, (1,)) >= 0.3 and c.counters["peer_timeouts"] == 2  # now peer 2 is waited for
    c.links.on_liveliness(_Token(2, False))  # gone again
    assert timed(5, (1,)) < 0.2 and c.counters["peer_timeouts"] == 2 and c.counters["peer_left"] == 1
    assert c.links.proven == {1} and len(_cmds(c)) == 6


class _Sample:
    def __init__(self, data: bytes):
        self.payload = type("B", (), {"to_bytes": lambda s, d=data: d})()
        self.attachment = None


class _Ring:
    """A ring-buffer subscriber whose share 'arrives' while the control path waits on it."""

    def __init__(self, samples):
        self.samples = list(samples)
        self.blocked = 0

    def try_recv(self):
        return None

    def recv(self):
        self.blocked += 1
        return self.samples.pop(0)


def test_lockstep_takes_the_share_from_the_peer_ring():
    c = _ctrl(mode="lockstep", peer_timeout=5.0)
    law = _law(peers=((1, 0.8),))
    c.on_config(_cfg(1, law, 0, v0=0.0), None)
    ring = _Ring([_Sample(P.encode(P.Share(V, 0, 1, 17.4, 1)))])
    c.links.subs[1] = ring
    c.links.rings[1] = (ring, c.links.handler(1))
    _meas(c, 0, *_state(0))
    (m,) = _cmds(c)
    assert ring.blocked == 1 and c.counters["rx.share.1"] == 1 and c.counters["peer_timeouts"] == 0
    assert m.u == pytest.approx(law.u(*_state(0), 0.0, [0.0, 17.4], (), 0), abs=1e-12)
    assert c.links.blocked_on is None


def test_tripped_peer_dropped_and_own_trip_freezes_the_integrator():
    """Measurement.tripped_mask: a tripped peer leaves the law in force (its share, fresh or
    not, is not used; lockstep does not wait for it); a tripped own DG has no consensus and
    a frozen integrator; the law comes back when the mask clears."""
    c = _ctrl(mode="lockstep", peer_timeout=5.0)
    law = _law(peers=((1, 0.8), (2, -0.6)))
    c.on_config(_cfg(1, law, 0), None)
    for k in range(0, 10):
        mask = 0b100 if 3 <= k < 6 else (0b001 if 6 <= k < 8 else 0)
        _shares(c, k, peers=(1,) if mask & 0b100 else (1, 2))  # tripped DG 2: no share waited for
        t0 = time.monotonic()
        _meas(c, k, *_state(k), mask=mask)
        assert time.monotonic() - t0 < 1.0
    got = _cmds(c)
    assert len(got) == 10 and c.counters["peer_timeouts"] == 0
    for m in got:
        k = m.tick
        sh = [math.nan, 17.3 + 0.01 * k, 17.6 + 0.01 * min(k, 2) if 3 <= k < 6 else 17.6 + 0.01 * k, 0.0]
        if 3 <= k < 6:
            want = law.without([2]).u(*_state(k), m.xi, sh, (), k)
        elif 6 <= k < 8:
            want = law.in_service(False).u(*_state(k), m.xi, sh, (), k)
        else:
            want = law.u(*_state(k), m.xi, sh, (), k)
        assert m.u == pytest.approx(want, abs=1e-12), k
    assert got[7].xi == got[6].xi and got[8].xi == got[7].xi  # frozen while tripped (6, 7)
    assert got[9].xi != got[8].xi and c.cfgs.law == law


def test_lead_is_stepped_then_dropped():
    """The law's lead in the commands (f = exp(-(k - a) h / tau)); once f < LEAD_OFF the law in
    force is the plain one (no lead left to evaluate per tick)."""
    from dcmg_model.local_law import LEAD_OFF

    tau = 0.005
    law = _law(peers=(), lead=P.Lead(10, tau, 0.4, -2.5, 0.26))
    c = _ctrl()
    c.on_config(_cfg(1, law, 10, v0=0.0), None)
    n_off = math.ceil(tau / H * math.log(1 / LEAD_OFF)) + 2
    for k in range(10, 10 + n_off + 5):
        _meas(c, k, *_state(k))
    got = _cmds(c)
    v = 0.0
    for m in got:
        k = m.tick
        f = math.exp(-(k - 10) * H / tau)
        f = f if f >= LEAD_OFF else 0.0
        Vk, Ik = _state(k)
        want = 48.7 + f * 0.26 - 2.0 * (Vk - 48.0 - f * 0.4) - 5.0 * (Ik - 13.5 + f * 2.5) - 500.0 * v
        assert m.xi == pytest.approx(v, abs=1e-15) and m.u == pytest.approx(want, abs=1e-9), k
        v += H * (Vk - 48.0 - f * 0.4)
    assert c.cfgs.law.lead is None and c.cfgs.settle_at > 10**15


def test_config_checked_and_log_batched():
    c = _ctrl(log_every=4)
    with pytest.raises(P.ProtocolError, match="peer j = 0"):
        c.on_config(_cfg(1, R(_law(), peers=(P.Peer(0, 1.0),)), 0), None)
    with pytest.raises(P.ProtocolError, match="lead.tick = 3 is not its activation_tick = 0"):
        c.on_config(_cfg(1, _law(lead=P.Lead(3, 0.2, 0.0, 0.0, 0.0)), 0), None)
    c.on_config(_cfg(1, _law(), 0), None)
    c.on_config(_cfg(1, _law(), 0), None)
    assert c.counters["config_duplicates"] == 1 and c.counters["configs"] == 1
    _run(c, range(0, 9))
    logs = [a[0] for n, a in c.deferred if n == "_put_log"]
    assert [(m.seq, len(m.commands), len(m.shares)) for m in logs] == [(0, 4, 4), (1, 4, 4)]
    assert [s.tick for s in logs[1].shares] == [4, 5, 6, 7] and logs[1].shares[0].s == pytest.approx(
        _state(4)[1] / P_N)
    c.pub_log = _Pub()
    c.finish()
    last = P.decode(c.pub_log.sent[0], P.ControllerLog)
    assert last.final and last.seq == 2 and [m.tick for m in last.commands] == [8]


# ---------------------------------------------------------------- the secondary layer (issue 11 item 3)
R_T0 = scenarios.paper().grid.dgs[0].R_t  # [ohm] DG 0's filter resistance


def test_first_config_without_v0_starts_bumplessly_from_the_measurement():
    """v0 = None: the first command is V + R_t I_t (the filter's equilibrium command,
    dI_t/dt = 0) with the law's terms of that tick; from then on the plain law."""
    c = _ctrl()
    law = _law(peers=((1, 0.8),))
    c.on_config(_cfg(1, law, 0), None)
    got = _run(c, range(0, 5), share_peers=(1,))
    V0, I0 = _state(0)
    assert got[0].u == pytest.approx(V0 + R_T0 * I0, abs=1e-9) and c.counters["bumpless_start"] == 1
    assert got[0].xi == pytest.approx(law.v_for(V0 + R_T0 * I0, V0, I0, [math.nan, 17.3], (), 0), abs=1e-15)
    for m0, m1 in zip(got, got[1:]):
        Vk, Ik = _state(m1.tick)
        assert m1.xi == pytest.approx(m0.xi + H * law.dv(_state(m0.tick)[0]), abs=1e-15)
        assert m1.u == pytest.approx(law.u(Vk, Ik, m1.xi, [math.nan, 17.3 + 0.01 * m1.tick], (), m1.tick), abs=1e-9)
    c2 = _ctrl()
    c2.on_config(_cfg(1, law, 0, v0=0.0), None)  # v0 given: no bumpless start
    assert _run(c2, [0], share_peers=(1,))[0].xi == 0.0 and c2.counters["bumpless_start"] == 0


def _sec_law(**kw):
    return R(_law(**kw), sec=(P.Peer(1, 20.0), P.Peer(2, 10.0)))


def test_delta_stepped_in_the_commands_and_frozen_when_tripped():
    """The command of tick k carries delta_i(k); delta_i(k+1) = delta_i(k) - h sum kappa_ij (s_i - s_j)
    over the secondary peers (a secondary-only peer is subscribed to and waited for as any);
    a stale peer drops out of the sum; while the own DG is tripped delta is frozen, and for
    JOIN_HOLD_S after its breaker closes (the integrator runs again at once)."""
    c = _ctrl()
    law = _sec_law(peers=((1, 0.8),))
    c.on_config(_cfg(1, law, 0, v0=0.0), None)
    assert c.deferred[-1][0] == "prepare"
    for k in range(0, 40):
        _shares(c, k, peers=(1,) if 10 <= k < 20 else (1, 2))  # peer 2 goes stale (stale_ticks = 3)
        _meas(c, k, *_state(k), mask=0b001 if 30 <= k < 35 else 0)
    got = _cmds(c)
    assert got[0].delta == 0.0 and c.links.peers == [1, 2]  # 2: a secondary-only peer, read like any
    last2 = lambda k: 9 if 10 <= k < 20 else k  # noqa: E731
    for m0, m1 in zip(got, got[1:]):
        k = m0.tick
        Ik = _state(k)[1]
        sh = [math.nan, 17.3 + 0.01 * k, 17.6 + 0.01 * last2(k), 0.0]
        if 30 <= k < 35:
            assert m1.delta == m0.delta and m1.xi == m0.xi, k
            continue
        if k >= 35:  # the breaker closed at 35: delta held, xi running
            assert m1.delta == m0.delta and m1.xi != m0.xi, k
            continue
        want = m0.delta + H * law.secondary(Ik, sh, skip=m0.stale)
        assert m1.delta == pytest.approx(want, abs=1e-14), k
        assert m0.u == pytest.approx(law.u(*_state(k), m0.xi, sh, m0.stale, k, m0.delta), abs=1e-9), k
    assert any(m.stale == [2] for m in got) and abs(got[-1].delta) > 1e-3


def test_delta_kept_across_a_switch_and_u_continuous():
    """At a switch of law delta_i is kept (the new law evaluated with it), u stays continuous,
    and a config's delta0 sets the state a (re)started controller begins with."""
    a = 30
    c, twin = _ctrl(transfer_ticks=20), _ctrl()
    old, new = _sec_law(), R(_sec_law(V_r=47.8, u_s=48.2, I_ref=15.0), sec=(P.Peer(1, 5.0),))
    for x in (c, twin):
        x.on_config(_cfg(1, old, 0, v0=0.001), None)
    c.on_config(_cfg(2, new, a), None)
    got, ref = _run(c, range(0, a + 10)), _run(twin, range(0, a + 1))
    sw = got[a]
    assert sw.epoch == 2 and sw.delta == ref[a].delta and abs(sw.delta) > 1e-4  # kept
    assert sw.u == pytest.approx(ref[a].u, abs=1e-9)
    sh = [math.nan, 17.3 + 0.01 * a, 17.6 + 0.01 * a, 17.9 + 0.01 * a]
    assert got[a + 1].delta == pytest.approx(sw.delta + H * new.secondary(_state(a)[1], sh), abs=1e-14)
    c3 = _ctrl()
    c3.on_config(R(_cfg(1, old, 0, v0=0.0), delta0=0.25), None)
    assert _run(c3, [0])[0].delta == 0.25
    with pytest.raises(P.ProtocolError, match="delta0 = nan"):
        c3.on_config(R(_cfg(3, old, 0), delta0=math.nan), None)


def test_law_with_sec_round_trips_the_wire():
    cfg = R(_cfg(4, _sec_law(), 7, v0=0.1), delta0=-0.02)
    back = P.decode(P.encode(cfg), P.Config)
    assert back == cfg and back.law.sec == (P.Peer(1, 20.0), P.Peer(2, 10.0))
    cmd = P.Command(V, 3, 0, 48.0, 0.1, 4, 0, [2], 0.013)
    assert P.decode(P.encode(cmd), P.Command).delta == 0.013


def test_a_joining_peer_stays_out_of_the_secondary_sum(monkeypatch):
    """A peer whose breaker closes (its tripped bit clears) is out of the secondary sum for
    JOIN_HOLD_S (its current is not up yet), then back in; the consensus term has it at once."""
    import services.controller_law as CL
    monkeypatch.setattr(CL, "JOIN_HOLD_S", 10 * H)
    c = _ctrl()
    law = _sec_law(peers=((1, 0.8), (2, 0.5)))
    c.on_config(_cfg(1, law, 0, v0=0.0), None)
    for k in range(0, 40):
        _shares(c, k, peers=(1, 2))
        _meas(c, k, *_state(k), mask=0b100 if k < 5 else 0)
    got = _cmds(c)
    for m0, m1 in zip(got, got[1:]):
        k = m0.tick
        sh = [math.nan, 17.3 + 0.01 * k, 17.6 + 0.01 * k, 0.0]
        held = k < 5 or 5 <= k < 15  # tripped, then the join hold of 10 ticks
        ref = law.without([2]) if k < 5 else (law.without_sec([2]) if held else law)
        assert m1.delta == pytest.approx(m0.delta + H * ref.secondary(_state(k)[1], sh), abs=1e-14), k
        assert m0.u == pytest.approx(ref.u(*_state(k), m0.xi, sh, (), k, m0.delta), abs=1e-9), k
    assert c.cfgs.join_hold == {} and c.cfgs.law == law
