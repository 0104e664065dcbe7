"""Re-design without lost communication links (Options.forbidden_links, redesign_without)."""

import numpy as np
import pytest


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
    v, _ = verify(d, paper_sc, simulate=False)
    assert v.max_real_eig < 0
    with pytest.raises(DesignError) as e:
        redesign_without(None, paper_sc, lost_links=[(0, 9)])
    assert e.value.stage == "redesign (input)" and "(0, 9)" in str(e.value)


def test_forbidden_links_option_in_full_design(paper_sc, designs):
    from codesign.formulations import Options
    from codesign.pipeline import Designer
    assert designs["hard"][1].k[1, 2] != 0.0  # used when allowed
    d = Designer("robust", "hard", Options(forbidden_links=((1, 2),))).design(paper_sc)
    assert d.k[1, 2] == 0.0 and d.k[2, 1] == 0.0
    assert d.certificate.valid


def test_absent_dg_others_keep_a_consensus(paper_sc, designs):
    from codesign.pipeline import redesign_without
    D0, d0 = designs["soft"]
    d = redesign_without(None, paper_sc, previous=d0, absent_dgs=[2])
    assert not d.k[2].any() and not d.k[:, 2].any()
    assert d.global_.links  # DGs 0, 1, 3 still talk (connectivity per component)
    assert d.certificate.valid
