"""Islands (issue 12) in the co-design: a certified design of a split grid has no link across
its islands (the block-diagonal certificate), is re-checked independently, and `dcmg simulate`
(offline, the ideal manager) shares within each island after a split and a reclose."""

from __future__ import annotations

from pathlib import Path

import msgspec
import numpy as np
import pytest

from codesign.pipeline import Designer
from codesign.verify import verify
from dcmg_model.equilibrium import operating_point
from dcmg_model.io import load_grid
from dcmg_model.network import arrays
from dcmg_model.schema import LineEvent, Scenario
from dcmg_model.simulate import ideal_redesign, simulate

GRID8 = Path(__file__).parents[2] / "services" / "drills" / "grids" / "islands8.toml"
BRIDGE = 8  # L9


@pytest.fixture(scope="module")
def designed():
    g = load_grid(GRID8)
    D = Designer()
    return g, D, D.design(g)


def test_split_redesign_is_certified_without_links_across_islands(designed):
    g, D, d = designed
    split = msgspec.structs.replace(g, lines=[ln for l, ln in enumerate(g.lines) if l != BRIDGE])
    d2 = D.redesign_without(split, previous=d)
    assert d2.certified and d2.certificate.slack_trace == 0.0
    k, kappa = np.asarray(d2.global_.k), np.asarray(d2.secondary.kappa)
    assert np.all(k[:4, 4:] == 0) and np.all(k[4:, :4] == 0)
    assert np.all(kappa[:4, 4:] == 0) and np.all(kappa[4:, :4] == 0)
    assert np.any(k[:4, :4]) and np.any(k[4:, 4:])  # each island keeps a consensus of its own
    # the independent checks of the certificate: eigenvalues and H-inf of both loops
    v, _ = verify(d2, None, simulate=False)
    assert v.max_real_eig < 0 and v.secondary["max_real_eig"] < 0 and v.secondary["certificate_recomputed_valid"]
    # the manager's per-island operating point of the same configuration is the design's
    closed = np.ones(g.L, bool)
    closed[BRIDGE] = False
    op = operating_point(g, closed=closed)
    assert np.allclose(op.V_r, d2.equilibrium.V_r, atol=1e-9)


def test_offline_split_and_reclose_share_within_each_island(designed):
    """dcmg simulate's ideal manager (the operating point after every event) on a split and a
    reclose, with the design's gains: 1 s after the split the sharing spread within each island
    is below 0.1 % and V within 0.1 % of the island's V_r; 2 s after the reclose the merged
    point is back (spread below 0.1 %)."""
    g, _, d = designed
    law = d.law(g)
    sc = Scenario("split", g, 5.0, [LineEvent(1.0, "L9", False), LineEvent(3.0, "L9", True)])
    r = simulate(sc, law, control_period=1e-3, redesign=ideal_redesign)
    P_n = arrays(g).P_n
    closed = np.ones(g.L, bool)
    closed[BRIDGE] = False
    for t_end, op in ((2.0, operating_point(g, closed=closed)), (4.99, operating_point(g))):
        k = int(round(t_end / 1e-3))
        assert np.max(np.abs(r.V[k] - op.V_r) / op.V_r) < 1e-3
        for n in range(op.n_islands):
            s = r.I_t[k][op.island == n] / P_n[op.island == n]
            assert np.ptp(s) / s.mean() < 1e-3
    assert any("islands {DG1, DG2, DG3, DG4} I_s" in e["description"] for e in r.events)


def test_design_progress_only_on_a_terminal():
    """Issue 16 item 4: each phase of `dcmg design` (co-design, verification, figure) shows its
    elapsed time on a terminal; nothing when stderr is not one."""
    import io
    import time

    from codesign.cli_support import Ticker

    class Tty(io.StringIO):
        def isatty(self):
            return True

    tty, pipe = Tty(), io.StringIO()
    for stream in (tty, pipe):
        with Ticker("dcmg design: co-design (N = 4)", stream):
            time.sleep(0.7)
    assert pipe.getvalue() == ""
    out = tty.getvalue()
    assert "dcmg design: co-design (N = 4):    0." in out and out.endswith(" s\n") and out.count("\r") >= 2
