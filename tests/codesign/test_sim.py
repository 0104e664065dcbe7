"""Nonlinear run of the paper's load sequence with the designed law (acceptance of issue 3)."""

import pytest

from codesign.verify import simulation_checks


@pytest.mark.parametrize("graph", ["soft", "hard"])
def test_paper_sequence_acceptance(designs, paper_sc, graph):
    _, d = designs[graph]
    s = simulation_checks(d, paper_sc)
    c = s["checks"]
    assert c["within_1pct_end_of_every_stage"]
    assert c["smaller_transient_than_droop_every_event"]
    assert c["spread_le_1pct_at_nominal"]
    assert c["consensus_earns_links_every_event"]
