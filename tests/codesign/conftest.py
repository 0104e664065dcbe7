import warnings

import pytest

warnings.filterwarnings("ignore", module="cvxpy")


@pytest.fixture(scope="session")
def paper_sc():
    from dcmg_model import scenarios
    return scenarios.paper()


@pytest.fixture(scope="session")
def designs(paper_sc):
    """Robust designs of the benchmark, soft and hard graph (one solve each per session)."""
    from codesign.pipeline import Designer
    out = {}
    for graph in ("soft", "hard"):
        d = Designer("robust", graph)
        out[graph] = (d, d.design(paper_sc))
    return out
