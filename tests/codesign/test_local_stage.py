"""A DG's own local stage and the independent re-check of a published one (issue 14 item 3;
codesign/local_stage.py)."""

from __future__ import annotations

import numpy as np
import pytest

from codesign.local_stage import check, dg_inputs, global_loc, solve_dg
from codesign.pipeline import Designer


@pytest.fixture(scope="module")
def stages(paper_sc):
    p = Designer().problem(paper_sc)
    return p, [solve_dg(p, i) for i in range(paper_sc.grid.N)]


def test_each_dg_solves_its_own_stage_and_the_recheck_accepts_it(stages):
    p, st = stages
    for s in st:
        c = check(p, s.dg, s.K0, s.P, s.tau, s.gamma)
        assert c.ok, c.why
        assert c.max_eig_F < 0 < c.min_eig_P and c.gain_used_V <= c.headroom_V * (1 + 1e-9)
        inp = dg_inputs(p, s.dg)
        assert (inp.a, inp.b) == (s.inputs.a, s.inputs.b) and inp.a < inp.b


def test_a_forged_or_wrong_certificate_is_refused_with_its_figure(stages, paper_sc):
    p, st = stages
    s = st[1]
    cases = {
        "not positive definite": (s.K0, -s.P, s.tau, s.gamma),
        "does not hold at the published values": (s.K0, s.P, s.tau, 1e-3 * s.gamma),  # a gain it cannot have
        "not symmetric": (s.K0, s.P + np.triu(np.full((3, 3), 1e-3 * abs(s.P).max()), 1), s.tau, s.gamma),
        "< 0": (s.K0, s.P, -1.0, s.gamma),
        "not finite": (s.K0, np.where(np.eye(3) > 0, np.nan, s.P), s.tau, s.gamma),
        "must be > 0": (s.K0, s.P, s.tau, 0.0),
    }
    for want, (K0, P, tau, gamma) in cases.items():
        c = check(p, 1, K0, P, tau, gamma)
        assert not c.ok and want in c.why, (want, c.why)
    # another DG's certificate (its own parameters and sector) does not certify DG 1
    c = check(p, 1, st[0].K0, st[0].P, st[0].tau, st[0].gamma)
    assert not c.ok, "DG 0's certificate passed for DG 1"
    # the gains of the certificate changed after it was made
    c = check(p, 1, s.K0 * np.array([4.0, 1.0, 1.0]), s.P, s.tau, s.gamma)
    assert not c.ok and "DG 1" in c.why
    assert "not a DG index" in check(p, 7, s.K0, s.P, s.tau, s.gamma).why
    assert "malformed" in check(p, 1, [1.0, 2.0], s.P, s.tau, s.gamma).why


def test_the_global_stage_on_the_dgs_gains_is_certified_and_checked_independently(stages, paper_sc):
    """Only the global stage runs on the DGs' K0; the certificate is re-evaluated without slack and
    the linearised closed loop of the result is stable (codesign.verify, eigenvalues)."""
    from codesign.artifact import Covers
    from codesign.verify import verify

    p, st = stages
    dz = Designer()
    loc = global_loc(dz.problem(paper_sc), st)
    d = dz.global_stage(paper_sc, loc, Covers(basis="redesign", local_by_dgs=list(range(4))))
    assert d.certificate.valid and d.certificate.slack_trace == 0.0
    assert np.allclose(d.K0, [s.K0 for s in st]) and "solved by the DGs" in d.certificate.covers.text()
    v, rep = verify(d, paper_sc, simulate=False)
    assert v.max_real_eig is not None and v.max_real_eig < 0, v
    # a stage list that skips a DG is refused before any solve
    with pytest.raises(ValueError, match="one local stage per DG"):
        global_loc(p, st[:3])
    bad = list(st)
    bad[2] = type(st[2])(2, st[2].K0, -st[2].P, st[2].tau, st[2].gamma, st[2].inputs)
    with pytest.raises(ValueError, match="not positive definite"):
        global_loc(p, bad)
