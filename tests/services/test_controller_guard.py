"""The controller's own config path rejects configs that do not come from the manager
(issue 6: identity, stale epoch, signature), using services/security.ConfigGuard."""

import msgspec
import pytest

from dcmg_model import scenarios
from services import protocol as P
from services import security
from services.controller import Controller


def _config(epoch: int, manager: str = "manager", dg: int = 0) -> P.Config:
    return P.Config(P.SCHEMA_VERSION, epoch, dg, [-2.0, -5.0, -500.0], 48.0, 48.7, 13.5, 0.7552,
                    [P.Peer(1, -0.2)], 100, 1e-3, 3, None, "test", "test", manager=manager)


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
    bad = msgspec.structs.replace(security.sign(_config(2), k0), K0=[-9.0, -5.0, -500.0])
    c.on_config(bad, None)
    assert c.counters["config_rejected"] == 3
