"""Speed devices of the global stage that must not change what is certified."""

import numpy as np
import pytest


def _data(paper_sc, designs, k, pattern):
    from codesign.global_ import RobustData
    D, d = designs["soft"]
    p = D.problem(paper_sc)
    m = p.model
    c0 = np.column_stack([np.zeros(m.N), m.L_t / 2, np.zeros(m.N)])
    return RobustData(m, p.sector, d.K0, c0, [], k_fixed=k, free_I_column=True, k_pattern=pattern), m


def test_sparse_consensus_pattern_is_the_same_matrix(paper_sc, designs):
    """The analysis LMI built on the support of k only (sparse, for the chordal decomposition)
    is entry for entry the matrix built with every consensus entry present."""
    from codesign.global_ import RobustLayout, robust_terms
    d = designs["soft"][1]
    k = d.k
    assert (k != 0).any() and (k == 0).sum() > 4  # a real sparse pattern
    dense, m = _data(paper_sc, designs, k, np.ones_like(k, bool))
    sparse, _ = _data(paper_sc, designs, k, None)
    lay = RobustLayout(m.N, m.nL, 0)
    Td, Ts = robust_terms(dense, lay), robust_terms(sparse, lay)
    assert len(Ts.k) < len(Td.k)  # fewer structural entries
    rng = np.random.default_rng(0)
    for _ in range(3):
        x = rng.normal(size=lay.vars.size)
        assert np.array_equal(Td.evaluate(x) != 0, Ts.evaluate(x) != 0)
        assert np.allclose(Td.evaluate(x), Ts.evaluate(x), rtol=1e-13, atol=0)


def test_pattern_must_cover_k(paper_sc, designs):
    k = designs["soft"][1].k
    pat = np.zeros_like(k, bool)
    data, _ = _data(paper_sc, designs, k, pat)
    with pytest.raises(ValueError, match="outside k_pattern"):
        data.pattern()


def test_blas_threads_set_and_restored():
    from codesign.solve import _openblas_libs, blas_threads
    libs = _openblas_libs()
    if not libs:
        pytest.skip("no OpenBLAS loaded")
    before = [g() for g, _ in libs]
    with blas_threads(1):
        assert all(g() == 1 for g, _ in libs)
    assert [g() for g, _ in libs] == before


def test_redesign_resolve_is_certified_and_numpy_checked(paper_sc, designs):
    """The re-solve (cheap Clarabel settings first) is valid only by the numpy re-check."""
    import msgspec
    from codesign.lmi import min_eig
    from codesign.pipeline import Designer
    g2 = msgspec.structs.replace(paper_sc.grid, dgs=[msgspec.structs.replace(
        dg, load=msgspec.structs.replace(dg.load, P=dg.load.P * 1.2)) for dg in paper_sc.grid.dgs])
    sc2 = msgspec.structs.replace(paper_sc, grid=g2)
    D = Designer("robust", "soft")
    D.design(paper_sc)
    d2 = D.redesign(sc2)
    s = D.last_solution
    assert s.timing["n_solves"] >= 1 and d2.certificate.valid
    w, pm = s.check()
    assert w == d2.certificate.min_eig and w > 0 and pm > 0
