"""Local stages solved in the DG processes (issue 14 item 3; services/local_stages.py): the
manager reviews each published one (signature, grid, certificate - never on trust), refuses a
forged or wrong one, and runs only the global stage on the accepted gains."""

from __future__ import annotations

import json

import msgspec
import numpy as np
import pytest

from services import protocol as P
from services import security
from services.local_stages import adopt, collect, grid_digest, own_stage, problem_of, review

MASTER = bytes(range(32))


@pytest.fixture(scope="module")
def paper():
    from dcmg_model import scenarios

    return scenarios.paper()


@pytest.fixture(scope="module")
def signed(paper):
    """Every DG's own local stage, signed with its own key (derived from MASTER)."""
    return {i: own_stage(paper, i, security.derive_key(MASTER, security.controller_identity(i)))
            for i in range(paper.grid.N)}


@pytest.fixture(scope="module")
def design0(paper):
    from codesign.pipeline import design

    return design(paper)


def _forged(msg: P.LocalStageMsg, key: bytes) -> P.LocalStageMsg:
    """The DG's own message with its k_V quadrupled after the certificate was made, signed
    with the DG's genuine key (a controller that publishes a wrong certificate)."""
    K0 = list(msg.K0)
    K0[0] *= 4.0
    return security.sign(msgspec.structs.replace(msg, K0=K0, sig=b""), key)


def test_review_checks_the_signature_the_grid_and_the_certificate(paper, signed):
    p = problem_of(paper)
    g = paper.grid
    for i, m in signed.items():
        r = review(p, g, m, MASTER)
        assert r["accepted"] and r["max_eig_F"] < 0 < r["min_eig_P"], r
    m1 = signed[1]
    k0 = security.derive_key(MASTER, security.controller_identity(0))
    cases = {
        "signature does not verify": security.sign(msgspec.structs.replace(m1, sig=b""), k0),  # DG 0's key
        "(unsigned)": msgspec.structs.replace(m1, sig=b""),
        "signed by 'controller-0'": msgspec.structs.replace(m1, controller=security.controller_identity(0)),
        "another grid": security.sign(msgspec.structs.replace(m1, grid_digest="0" * 24, sig=b""),
                                      security.derive_key(MASTER, security.controller_identity(1))),
        "does not hold at the published values": _forged(m1, security.derive_key(MASTER, security.controller_identity(1))),
        "not a DG index": msgspec.structs.replace(m1, dg=9),
        # a DG without a local controller of its own says so (publish_own): no wait for it
        "found no local controller of its own: local (synthesis)": security.sign(msgspec.structs.replace(
            m1, K0=[], P=[], why="local (synthesis): DG DG2: binding: sector", sig=b""),
            security.derive_key(MASTER, security.controller_identity(1))),
    }
    for want, m in cases.items():
        r = review(p, g, m, MASTER)
        assert not r["accepted"] and want in r["why"], (want, r["why"])
    # without a master key nothing is signed: the certificate alone decides
    assert review(p, g, msgspec.structs.replace(m1, sig=b""), None)["accepted"]
    assert grid_digest(g) == m1.grid_digest


def test_the_manager_refuses_a_forged_stage_published_on_zenoh(paper, signed, design0):
    """Three DGs answer local/<i> with their own stage, DG 2 with a forged one, over a real
    Zenoh router on loopback; the manager's intake (a spawned process, a client session)
    gathers them, the review refuses DG 2's with its figure, DG 2 keeps the manager's own
    gains and the global stage on the others' is certified."""
    from services.zsession import free_port, open_session, router_config

    ep = f"tcp/127.0.0.1:{free_port()}"
    keys = P.Keys(paper.grid.name)
    k2 = security.derive_key(MASTER, security.controller_identity(2))
    msgs = {**signed, 2: _forged(signed[2], k2)}
    with open_session(router_config(ep)) as s:
        qs = [s.declare_queryable(keys.local(i), (lambda data, i=i: lambda q: q.reply(keys.local(i), data))(
            P.encode(m))) for i, m in msgs.items()]
        got, bad = collect(ep, paper.grid.name, paper.grid.N, timeout=30.0)
        for q in qs:
            q.undeclare()
    assert sorted(got) == [0, 1, 2, 3] and bad == []
    d, recs = adopt(paper, design0, got, MASTER)
    assert [r["accepted"] for r in recs] == [True, True, False, True], recs
    assert "does not hold" in recs[2]["why"] and "manager's own" in recs[2]["kept"]
    assert d.certificate.valid and d.certificate.covers.local_by_dgs == [0, 1, 3]
    K0 = np.asarray(d.K0)
    assert np.allclose(K0[2], design0.K0[2]) and np.allclose(K0[0], signed[0].K0)


def test_a_malformed_local_stage_payload_is_named_not_fatal(paper):
    from services.local_stages import _take

    got, bad = {}, []
    _take(b"\x93\x01\x02", got, bad)
    _take(P.encode(P.Control(P.SCHEMA_VERSION, "start")), got, bad)
    assert got == {} and len(bad) == 2 and all("LocalStageMsg" in b for b in bad), bad


def test_a_live_run_where_every_controller_solves_its_own_local_stage(tmp_path):
    """`dcmg up --local-stages dg`: every controller solved and published its own local stage;
    manager.json and the manager's log show each re-checked and accepted, and the run's
    design is the global stage on those gains."""
    from .conftest import launcher, launcher_log

    with launcher(tmp_path, "--scenario", "paper", "--duration", "0.5", "--record", "essential",
                  "--local-stages", "dg") as (p, ep, out):
        rc = p.wait(180)
    assert rc == 0, launcher_log(tmp_path)
    man = json.loads((out / "manager.json").read_text())
    ls = man["local_stages"]
    assert [r["dg"] for r in ls] == [0, 1, 2, 3] and all(r["accepted"] for r in ls), ls
    assert all(r["max_eig_F"] < 0 < r["min_eig_P"] and r["solve_s"] > 0 for r in ls), ls
    mlog = (out / "logs" / "manager.log").read_text()
    assert mlog.count("accepted (re-checked") == 4, mlog
    for i in range(4):
        clog = (out / "logs" / f"controller-{i}.log").read_text()
        assert "local stage solved" in clog, clog
    d = json.loads((out / "design.json").read_text())
    assert d["certificate"]["valid"] and d["certificate"]["covers"]["local_by_dgs"] == [0, 1, 2, 3]
    assert np.allclose([e["K0"] for e in d["local"]], [r["K0"] for r in ls])
