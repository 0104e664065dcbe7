"""The standby manager's lease (issue 17 item 2): services/manager/lease.py, the term in the
controllers' config guard, the plant's wait for acks of the newest term only, and split brain."""

from __future__ import annotations

import pytest

from dcmg_model.local_law import LocalLaw, Peer
from services import protocol as P
from services import security
from services.controller_law import ConfigIntake
from services.manager.lease import TERM_SLOTS, Lease
from services.plant_events import ConfigAcks

V = P.SCHEMA_VERSION


def _cfg(epoch, term, manager="manager", activation=100, dg=0):
    law = LocalLaw(dg=dg, K0=(-6.0, -6.0, -400.0), V_r=48.0, u_s=48.7, I_t_ref=13.0, P_n=0.7552, h=1e-3,
                   peers=(Peer(1, -0.3),))
    return P.Config(V, epoch, dg, law, activation, 3, None, "t", "test", manager=manager, term=term)


def test_manager_zero_alone_takes_at_once_with_term_zero():
    lz = Lease(0, grace_s=1.0, now=0.0)
    assert lz.decide(0.0) == "take" and lz.active and lz.term == 0  # as before terms existed
    assert lz.decide(5.0) is None


def test_a_standby_follows_then_takes_over_with_a_newer_unique_term():
    s = Lease(1, grace_s=1.0, now=0.0)
    s.alive(0, True)
    assert s.decide(0.0) is None and s.decide(10.0) is None  # manager 0 is alive: it holds the lease
    s.lease(0, term=0, epoch=5, active=True, now=10.0)
    s.alive(0, False)  # manager 0's liveliness goes (killed)
    assert s.decide(10.01) == "take" and s.active
    assert s.term == 1 and s.term % TERM_SLOTS == 1 and s.max_epoch == 5
    # manager 0 restarts: it follows for grace_s, then takes the lease back with a term above 1
    z = Lease(0, grace_s=1.0, now=20.0)
    z.alive(1, True)
    z.lease(1, term=1, epoch=7, active=True, now=20.1)
    assert z.decide(20.5) is None  # still following (adopting manager 1's state)
    assert z.decide(21.0) == "take" and z.term == TERM_SLOTS and z.term > 1
    s.alive(0, True)
    assert s.decide(21.1) == "yield" and not s.active  # the lower id is back


def test_a_standby_alone_does_not_take_the_lease_before_it_followed_one():
    s = Lease(1, grace_s=1.0, now=0.0, alone_s=60.0)
    assert s.decide(0.5) is None and s.decide(59.0) is None  # manager 0 may still be starting up
    assert s.decide(60.0) == "take"  # a standby started on its own


def test_split_brain_resolves_to_one_manager_and_no_controller_takes_the_losing_term():
    """Two managers active at once (a partition between them, healed): the higher id yields,
    the lower one renews with a term above both; the controllers' guard and intake refuse the
    losing term's configs from the first newer one on, and drop its pending ones; the plant
    does not wait for acks of a term that lost."""
    a, b = Lease(0, now=0.0), Lease(1, now=0.0, alone_s=0.0)
    assert a.decide(0.0) == "take" and b.decide(0.0) == "take"  # partitioned: both active
    assert (a.term, b.term) == (0, 1)
    intake = ConfigIntake(0, 2, 0.7552, "feedforward", 0, __import__("collections").Counter(), "controller/0")
    intake.guard = security.ConfigGuard("manager,manager-1", dg=0)
    acks = ConfigAcks()
    for c in (_cfg(3, a.term, activation=500), _cfg(4, b.term, "manager-1", activation=600)):
        acks.config(c)
        assert intake.offer(c)
    # heal: each sees the other's liveliness and lease (leases go out once a second)
    t = 5.0
    for x, y in ((a, b), (b, a)):
        x.alive(y.mid, True)
        x.lease(y.mid, y.term, 4, True, t)
    assert b.decide(t) == "yield" and not b.active
    assert a.decide(t) == "renew" and a.active and a.term > 1 and a.term % TERM_SLOTS == 0
    assert b.decide(t + 1) is None and a.decide(t + 1) is None  # one active manager, stable
    # the old term's config is refused, the renewed term's taken; the losing term's pending drops
    assert not intake.offer(_cfg(5, 0, activation=700))
    assert intake.guard.rejected["term"] == 1
    assert intake.offer(_cfg(5, a.term, activation=800))
    assert [c.term for c in intake.pending] == [a.term]
    assert intake.counters["config_dropped_old_term"] == 2
    assert not intake.offer(_cfg(6, b.term, "manager-1", activation=900))  # manager 1 lost: refused
    for c in (_cfg(5, a.term, activation=800), _cfg(6, b.term, "manager-1", activation=900)):
        acks.config(c)
    assert set(acks.epochs) == {5} and acks.term == a.term  # no wait for the losing term's epochs
    assert acks.missing(900, {0}) == [] and acks.missing(800, {0}) == [5]


def test_guard_orders_configs_by_term_then_epoch():
    g = security.ConfigGuard("manager,manager-1", dg=0)
    assert g.accept(_cfg(7, 0)).ok
    assert g.accept(_cfg(3, 1, "manager-1")).ok  # a newer term: whatever its epoch
    assert not g.accept(_cfg(8, 0)).ok and g.rejected["term"] == 1
    assert not g.accept(_cfg(2, 1, "manager-1")).ok and g.rejected["stale"] == 1
    assert not g.accept(_cfg(9, 1, "intruder")).ok and g.rejected["identity"] == 1
    ok, why = g.accept(_cfg(9, -1))
    assert not ok and "term = -1" in why


@pytest.mark.parametrize("mid", [-1, 16, True, 1.5])
def test_bad_manager_ids_are_named(mid):
    with pytest.raises(ValueError, match="manager id"):
        Lease(mid)


def test_a_lease_state_that_does_not_decode_is_counted_and_not_followed():
    """A standby given a lease message whose state is not a ManagerState keeps its own state,
    counts it (rejected.lease) and names the manager and term in its log; the service goes on."""
    import collections

    from services.manager.service import Manager

    class Core:
        lock = __import__("threading").RLock()
        adopted = 0

        def adopt(self, doc):
            self.adopted += 1

    m = object.__new__(Manager)  # the lease handling alone, without a session
    m.core, m.lease, m.mid, m.name = Core(), Lease(1, now=0.0), 1, "manager/1"
    m.counters, m._adopted = collections.Counter(), None
    bad = P.ManagerLease(V, "manager", 0, 0, 5, True, b'{"epoch": "five"}')
    m._on_lease_event(("lease", bad, 1.0))
    assert m.counters["rejected.lease"] == 1 and m.core.adopted == 0 and m._adopted is None
    assert m.lease.followed and m.lease.max_epoch == 5  # the lease itself was seen


def test_an_active_lease_seen_before_the_liveliness_token_keeps_the_standby_following():
    """CI failure of manager-failover: manager 0 publishes its lease before its liveliness
    token is up; the standby, seeing only the lease, took the lease too (split brain, and the
    renewed term of manager 0 after it).  An active lease is a manager alive."""
    s = Lease(1, grace_s=1.0, now=0.0)
    s.lease(0, term=0, epoch=1, active=True, now=0.1)  # no liveliness of manager 0 yet
    assert s.decide(0.2) is None and s.decide(5.0) is None and not s.active
    s.alive(0, True)
    assert s.decide(6.0) is None
    s.alive(0, False)  # killed: its token goes
    s.lease(0, term=0, epoch=1, active=True, now=6.1)  # a lease message in flight after that
    assert s.decide(6.2) == "take" and s.active  # not taken for a live manager again
    s.alive(0, True)  # restarted
    assert s.decide(7.0) == "yield"


def test_an_ack_that_overtakes_the_new_terms_config_is_kept_by_the_plant():
    """CI and fresh-clone failure of manager-failover (the takeover's epoch active 2.1 s after
    it was made): a controller's ack of the standby's first epoch reached the plant before that
    config did; the new term's config then dropped the epoch with the old term's tag, ack and
    all, and the lockstep plant waited its ack timeout."""
    acks = ConfigAcks()
    acks.config(_cfg(2, 0, activation=100, dg=0))
    acks.ack(P.ConfigAck(V, 0, 3, 585, False, 500))  # the ack of term 17's epoch 3 first ...
    acks.config(_cfg(3, 17, manager="manager-1", activation=585, dg=0))  # ... then its config
    assert acks.missing(585, {0}) == []
    acks.config(_cfg(4, 17, manager="manager-1", activation=610, dg=0))
    assert acks.missing(610, {0}) == [4]  # a config not acknowledged is still waited for
