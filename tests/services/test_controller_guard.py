"""The controller's own config path rejects configs that do not come from the manager
(issue 6: identity, stale epoch, signature), using services/security.ConfigGuard."""

import msgspec
import pytest

from dcmg_model import scenarios
from services import protocol as P
from services import security
from services.controller import Controller


def _law(dg: int = 0, peers=(P.Peer(1, -0.2),), lead=None, K0=(-2.0, -5.0, -500.0)) -> P.LocalLaw:
    return P.LocalLaw(dg=dg, K0=K0, V_r=48.0, u_s=48.7, I_t_ref=13.5, P_n=0.7552, h=1e-3,
                      peers=tuple(peers), lead=lead)


def _config(epoch: int, manager: str = "manager", dg: int = 0) -> P.Config:
    return P.Config(P.SCHEMA_VERSION, epoch, dg, _law(dg), 100, 3, None, "test", "test", manager=manager)


@pytest.fixture
def ctrl(monkeypatch):
    monkeypatch.delenv("DCMG_CONFIG_KEY", raising=False)
    monkeypatch.delenv("DCMG_CONFIG_KEY_FILE", raising=False)
    monkeypatch.delenv("DCMG_MANAGER_ID", raising=False)
    c = Controller(scenarios.paper(), 0)
    c.defer = lambda f: None  # no I/O worker in this unit test: the zenoh side is not opened
    return c


def test_config_from_non_manager_rejected(ctrl):
    ctrl.on_config(_config(1, manager="controller-1"), None)
    assert ctrl.counters["config_rejected"] == 1 and ctrl.pending == []
    ctrl.on_config(_config(1), None)  # the manager's own
    assert ctrl.counters["configs"] == 1 and [c.epoch for c in ctrl.pending] == [1]


def test_stale_epoch_rejected_after_newer(ctrl):
    ctrl.on_config(_config(5), None)
    ctrl.on_config(_config(3), None)
    assert ctrl.counters["config_rejected"] == 1
    assert [c.epoch for c in ctrl.pending] == [5]


def test_signed_configs_with_keys(monkeypatch):
    master = bytes(range(32))
    k0 = security.derive_key(master, security.controller_identity(0))
    monkeypatch.setenv("DCMG_CONFIG_KEY", k0.hex())
    c = Controller(scenarios.paper(), 0)
    c.defer = lambda f: None
    unsigned = _config(1)
    c.on_config(unsigned, None)
    assert c.counters["config_rejected"] == 1
    forged = security.sign(_config(1), security.derive_key(master, security.controller_identity(1)))
    c.on_config(forged, None)
    assert c.counters["config_rejected"] == 2
    good = security.sign(_config(1), k0)
    c.on_config(good, None)
    assert c.counters["configs"] == 1
    # a tampered good config (gain changed after signing) is rejected
    signed = security.sign(_config(2), k0)
    bad = msgspec.structs.replace(signed, law=msgspec.structs.replace(signed.law, K0=(-9.0, -5.0, -500.0)))
    c.on_config(bad, None)
    assert c.counters["config_rejected"] == 3


class _Pub:
    def __init__(self):
        self.sent = []

    def put(self, b):
        self.sent.append(b)


def _run_ticks(c, ticks, V, I_t):
    import time

    c.pub_share, c.pub_cmd, c.pub_log = _Pub(), _Pub(), _Pub()
    for k in ticks:
        c.on_meas(P.Measurement(P.SCHEMA_VERSION, k, k * 1e-3, 0, V, I_t, 10.0, 0,
                                time.monotonic_ns()), None)
    return [P.decode(b, P.Command) for b in c.pub_cmd.sent]


def test_reference_lead_in_the_control_law(monkeypatch):
    """A config's reference lead (docs/theory.md, law.lead): the commands equal Eq:Controller
    with V_r + f lead.V, I_t_ref + f lead.I, u_s + f lead.u and the integrator Eq:error with
    V_r + f lead.V, f = exp(-(k - activation) h / lead.tau); no lead: the plain law."""
    import math

    monkeypatch.delenv("DCMG_CONFIG_KEY", raising=False)
    monkeypatch.delenv("DCMG_CONFIG_KEY_FILE", raising=False)
    monkeypatch.delenv("DCMG_MANAGER_ID", raising=False)
    K0, V_r, u_s, I_ref, h, tau = [-2.0, -5.0, -500.0], 48.0, 48.7, 13.5, 1e-3, 0.2
    lV, lI, lu = 0.4, -2.5, 0.4 + 0.0558 * -2.5
    runs = {}
    for lead in (False, True):
        # lockstep: the law is checked, not the timing (realtime skips a measurement that a
        # loaded machine hands over later than one period: a flaky failure at n = 302 once)
        c = Controller(scenarios.paper(), 0, mode="lockstep")
        c.defer = lambda *a: None
        cfg = P.Config(P.SCHEMA_VERSION, 1, 0, _law(peers=(), K0=tuple(K0),
                                                    lead=P.Lead(10, tau, lV, lI, lu) if lead else None),
                       10, 3, 0.0, "t", "t")
        c.on_config(cfg, None)
        runs[lead] = _run_ticks(c, range(10, 410), 48.1, 13.0)
    v = 0.0
    for n, (plain, led) in enumerate(zip(runs[False], runs[True])):
        f = math.exp(-n * h / tau)
        want = (u_s + f * lu + K0[0] * (48.1 - V_r - f * lV) + K0[1] * (13.0 - I_ref - f * lI) + K0[2] * v)
        assert led.u == pytest.approx(want, abs=1e-9), n
        v += h * (48.1 - V_r - f * lV)
        assert plain.u != pytest.approx(led.u, abs=1e-6) or f < 1e-5
    assert len(runs[True]) == 400
    # a switch to a config whose lead has already decayed (it came late): no error, a command
    c2 = P.Config(P.SCHEMA_VERSION, 2, 0, _law(peers=(), K0=tuple(K0), lead=P.Lead(420, 0.001, lV, lI, lu)),
                  420, 3, None, "t", "t")
    c.on_config(c2, None)
    late = _run_ticks(c, range(500, 503), 48.1, 13.0)
    assert len(late) == 3 and c.epoch == 2 and c.counters["handler_errors"] == 0
    bad = msgspec.structs.replace(_config(7), law=_law(lead=P.Lead(100, -1.0, lV, lI, lu)))
    c = Controller(scenarios.paper(), 0)
    c.defer = lambda *a: None
    with pytest.raises(P.ProtocolError, match=r"lead.tau = -1.0"):
        c.on_config(bad, None)
