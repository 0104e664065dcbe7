"""Re-design without lost communication links (Problem.lost, Designer.redesign_without): a
per-call input on a long-lived Designer whose cached problems serve every contingency."""

import inspect
import multiprocessing as mp
import pickle

import msgspec
import numpy as np
import pytest


def _without_line(sc, l):
    g = sc.grid
    return msgspec.structs.replace(sc, grid=msgspec.structs.replace(g, lines=[x for n, x in enumerate(g.lines) if n != l]))


def test_forbidden_link_never_used_and_certified(paper_sc, designs):
    from codesign.errormodel import DesignError
    from codesign.global_ import allowed_pairs
    from codesign.pipeline import redesign_without
    from codesign.verify import verify
    D0, d0 = designs["soft"]
    assert d0.global_.links, "the benchmark design uses links"
    i, j = d0.global_.links[0]
    assert d0.k[i, j] != 0.0
    assert (i, j) not in allowed_pairs(4, paper_sc.grid.endpoints(), "soft", [(i, j)])
    d = redesign_without(None, paper_sc, lost_links=[(i, j)], previous=d0)
    assert d.k[i, j] == 0.0 and d.k[j, i] == 0.0
    assert [i, j] not in d.global_.links and d.global_.links  # still a consensus, without the lost link
    assert np.array_equal(d.K0, d0.K0)  # local gains kept
    assert d.certificate.valid and d.certificate.slack_trace == 0.0 and d.certificate.min_eig > 0
    cov = d.certificate.covers
    assert cov.basis == "redesign" and cov.forbidden_edges == [[min(i, j), max(i, j)]] and cov.gone_dgs == []
    assert d0.certificate.covers.basis == "design" and not d0.certificate.covers.forbidden_edges
    v, _ = verify(d, paper_sc, simulate=False)
    assert v.max_real_eig < 0
    with pytest.raises(DesignError) as e:
        redesign_without(None, paper_sc, lost_links=[(0, 9)])
    assert e.value.stage == "redesign (input)" and "(0, 9)" in str(e.value)
    with pytest.raises(DesignError, match="absent_dgs: 7"):
        redesign_without(None, paper_sc, absent_dgs=[7])


def test_forbidden_links_option_in_full_design(paper_sc, designs):
    from codesign.formulations import Options
    from codesign.pipeline import Designer
    assert designs["hard"][1].k[1, 2] != 0.0  # used when allowed
    d = Designer("robust", "hard", Options(forbidden_links=((1, 2),))).design(paper_sc)
    assert d.k[1, 2] == 0.0 and d.k[2, 1] == 0.0
    assert d.certificate.valid and d.certificate.covers.forbidden_edges == [[1, 2]]


def test_absent_dg_others_keep_a_consensus(paper_sc, designs):
    from codesign.pipeline import redesign_without
    D0, d0 = designs["soft"]
    d = redesign_without(None, paper_sc, previous=d0, absent_dgs=[2])
    assert not d.k[2].any() and not d.k[:, 2].any()
    assert d.global_.links  # DGs 0, 1, 3 still talk (connectivity per component)
    assert d.certificate.valid
    assert d.certificate.covers.basis == "redesign" and d.certificate.covers.gone_dgs == [2]
    assert d.certificate.covers.forbidden_edges == []  # the absent DG's links are in gone_dgs


def test_lost_links_are_per_call_not_options(paper_sc, designs):
    """A long-lived Designer: a contingency does not change its options, so the next call
    sees only its own lost links (the old code added them to options.forbidden_links)."""
    from codesign.pipeline import Designer, redesign_without
    d0 = designs["soft"][1]
    D = Designer("robust", "soft")
    opts = (D.options.forbidden_links, D.options.graph)
    a = D.redesign_without(paper_sc, lost_links=[(0, 1)], previous=d0)
    b = redesign_without(D, paper_sc, lost_links=[(1, 2)], previous=d0)  # the module function, same Designer
    assert (D.options.forbidden_links, D.options.graph) == opts == ((), "soft")
    assert a.k[0, 1] == 0.0 and a.k[1, 2] != 0.0  # (1, 2) is not forbidden in the first
    assert b.k[1, 2] == 0.0 and b.k[0, 1] != 0.0  # nor (0, 1) in the second
    assert b.certificate.covers.forbidden_edges == [[1, 2]]


def test_long_lived_designer_reuses_problems_and_matches_fresh(paper_sc, designs):
    """The manager's table on the benchmark: every designed link lost, every DG gone, a line
    open.  One Designer builds its global problems once per grid structure (link and DG
    contingencies: parameter-only re-solves) and gives exactly what a fresh Designer gives."""
    from codesign.pipeline import Designer
    d0 = designs["soft"][1]
    und = sorted({(min(i, j), max(i, j)) for i, j in d0.global_.links})
    table = [dict(lost_links=[e]) for e in und] + [dict(absent_dgs=[j]) for j in range(4)]
    D = Designer("robust", "soft")
    first = D.redesign_without(paper_sc, previous=d0, **table[0])
    nb = D.form.n_builds()
    assert nb == 2  # the topology SDP and the certificate LMI of this grid
    for kw in table:
        d = D.redesign_without(paper_sc, previous=d0, **kw)
        assert D.form.n_builds() == nb, f"{kw}: a new cvxpy problem was built"
        f = Designer("robust", "soft").redesign_without(paper_sc, previous=d0, **kw)
        assert d.certificate.valid == f.certificate.valid
        assert np.allclose(d.k, f.k, rtol=1e-9, atol=1e-12) and np.array_equal(d.k != 0, f.k != 0), kw
        assert d.global_.gamma == pytest.approx(f.global_.gamma, rel=1e-9)
    assert np.array_equal(first.k, D.redesign_without(paper_sc, previous=d0, **table[0]).k)
    # a line open: another grid structure -- one more certificate LMI (the topology SDP, the local
    # and index LMIs re-used), and none the second time the same grid comes
    sc1 = _without_line(paper_sc, 1)
    d = D.redesign_without(sc1, previous=d0)
    assert D.form.n_builds() == nb + 1
    f = Designer("robust", "soft").redesign_without(sc1, previous=d0)
    assert d.certificate.valid == f.certificate.valid and np.allclose(d.k, f.k, rtol=1e-9, atol=1e-12)
    D.redesign_without(sc1, previous=d0, lost_links=[tuple(und[0])])
    assert D.form.n_builds() == nb + 1


def _child(D, sc, d0, q):
    nb = D.form.n_builds()
    d = D.redesign_without(sc, lost_links=[(1, 2)], previous=d0)
    q.put((d.k.tolist(), D.form.n_builds() - nb))


def test_designer_survives_pickle_and_fork(paper_sc, designs):
    from codesign.pipeline import Designer
    d0 = designs["soft"][1]
    D = Designer("robust", "soft")
    D.redesign_without(paper_sc, lost_links=[(0, 1)], previous=d0)
    ref = Designer("robust", "soft").redesign_without(paper_sc, lost_links=[(1, 2)], previous=d0)
    D2 = pickle.loads(pickle.dumps(D))
    nb = D2.form.n_builds()
    assert np.array_equal(D2.redesign_without(paper_sc, lost_links=[(1, 2)], previous=d0).k, ref.k)
    assert D2.form.n_builds() == nb  # the cached problems came along
    ctx = mp.get_context("fork")
    q = ctx.Queue()
    p = ctx.Process(target=_child, args=(D, paper_sc, d0, q))
    p.start()
    k, new_builds = q.get(timeout=120)
    p.join(timeout=30)
    assert np.array_equal(np.array(k), ref.k) and new_builds == 0


def test_masked_topology_equals_the_reduced_one(paper_sc):
    """ShapeSDP with forbidden edges as a Parameter mask = the SDP built without them."""
    from codesign.global_ import ShapeSDP, allowed_pairs, comm_costs
    from dcmg_model.network import arrays
    g = paper_sc.grid
    pos = arrays(g).pos
    full = ShapeSDP(4, allowed_pairs(4, g.endpoints(), "soft"))
    for fb in ([(1, 2)], [(2, j) for j in range(4) if j != 2] + [(j, 2) for j in range(4) if j != 2]):
        red = ShapeSDP(4, allowed_pairs(4, g.endpoints(), "soft", fb))
        W_mask = full.solve(comm_costs(pos, full.und, g.endpoints(), "soft"), fb)
        W_red = red.solve(comm_costs(pos, red.und, g.endpoints(), "soft"))
        assert np.allclose(W_mask, W_red, atol=1e-6), fb
        assert all(W_mask[i, j] == 0.0 for i, j in fb)


def test_superset_pattern_without_zeros_is_the_support_problem(paper_sc, designs):
    """The certificate LMI built on every allowed pair, solved without its explicit zeros,
    hands Clarabel the data of the LMI built on the support of k: the same numbers."""
    from codesign.formulations import _c0
    from codesign.global_ import RobustData, RobustGlobal
    D, d = designs["soft"]
    p = D.problem(paper_sc)
    m = p.model
    k = d.k.copy()
    k[0, 1] = k[1, 0] = 0.0
    out = []
    for pat in (k != 0, ~np.eye(4, dtype=bool)):
        r = RobustGlobal(m, [])._run("analysis", RobustData(m, p.sector, d.K0, _c0(m), [], k_fixed=k,
                                                             free_I_column=True, k_pattern=pat), 1000.0,
                                     nonzero_only=True)
        out.append(r["x"])
    assert np.allclose(out[0], out[1], rtol=1e-9, atol=1e-12)


def test_formulations_share_one_interface(paper_sc, designs):
    from codesign.errormodel import DesignError
    from codesign.formulations import FORMULATIONS, Paper, Robust, get
    from codesign.problem import Formulation
    assert set(FORMULATIONS) == {"paper", "robust"}
    for cls in FORMULATIONS.values():
        assert issubclass(cls, Formulation)
        assert list(inspect.signature(cls.solve).parameters) == ["self", "p", "loc"]
        assert list(inspect.signature(cls.recertify).parameters) == ["self", "p", "prev", "force_solve"]
    assert Robust.keeps_local_gains and Robust.recertifies
    assert not Paper.keeps_local_gains and not Paper.recertifies
    with pytest.raises(DesignError, match="formulation = 'magic'.*paper, robust"):
        get("magic")
    D, d = designs["soft"]
    p = D.problem(paper_sc)
    with pytest.raises(DesignError, match="'paper' formulation cannot re-certify"):
        Paper().recertify(p, D.last_solution)
    with pytest.raises(DesignError, match="cannot keep given ones") as e:
        Paper().solve(p, loc={"K0": d.K0})
    assert e.value.stage == "local (kept K0)"
