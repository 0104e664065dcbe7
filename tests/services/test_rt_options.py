"""Bad values of the realtime / transfer options: clear errors naming the option and value,
before any process or session starts."""

import pytest

from dcmg_model import scenarios
from services.cli import main
from services.controller import Controller
from services.runtime import set_rt_priority


@pytest.mark.parametrize("prio", [-1, 100])
def test_rt_priority_out_of_range(prio):
    with pytest.raises(ValueError, match=rf"--rt-priority {prio}: expected 1..99"):
        set_rt_priority(prio, "test")


def test_rt_priority_zero_leaves_scheduling_alone():
    assert set_rt_priority(0, "test") == 0


def test_up_refuses_rt_priority_in_lockstep(capsys, tmp_path):
    rc = main(["up", "--scenario", "paper", "--mode", "lockstep", "--rt-priority", "10",
               "--out", str(tmp_path / "run")])
    err = capsys.readouterr().err
    assert rc != 0 and "--rt-priority 10" in err and "realtime only" in err and "Traceback" not in err
    assert not (tmp_path / "run" / "trace.parquet").exists()


@pytest.mark.parametrize("kw, msg", [({"transfer": "ramp"}, "transfer = 'ramp'"),
                                     ({"transfer_ticks": -1}, "transfer_ticks = -1")])
def test_controller_transfer_options(kw, msg):
    with pytest.raises(ValueError, match=msg):
        Controller(scenarios.paper(), 0, **kw)


def test_controller_transfer_cli_choices(capsys):
    with pytest.raises(SystemExit) as e:
        main(["controller", "--dg", "0", "--scenario", "paper", "--transfer", "ramp"])
    assert e.value.code == 2 and "invalid choice: 'ramp'" in capsys.readouterr().err
