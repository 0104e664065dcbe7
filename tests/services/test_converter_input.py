"""Bad input of the converter execution (issue 13 item 1): a command without its set-point
reaching a converter plant, a set-point with a field that is not finite, a measurement
without the converter's integrator state reaching a converter controller - each refused
with an error naming the field (Service.subscribe counts it; the service keeps running)."""

import pytest

from dcmg_model import scenarios
from dcmg_model.local_law import SetPoint
from services import protocol as P
from services.controller import Controller
from services.options import ControllerOptions, PlantOptions
from services.plant import Plant

V = P.SCHEMA_VERSION


def _cmd(sp):
    return P.Command(V, 0, 0, 48.0, 0.0, 1, 0, [], 0.0, sp)


def test_a_converter_plant_refuses_a_command_without_or_with_a_bad_set_point():
    p = Plant(scenarios.paper(), PlantOptions(execution="converter"))
    with pytest.raises(P.ProtocolError, match=r"no set-point \(sp\).*--execution converter"):
        p.on_command(_cmd(None), None)
    with pytest.raises(P.ProtocolError, match=r"set-point of DG 0: r = inf"):
        p.on_command(_cmd(SetPoint(1.0, float("inf"), -3.0, -0.5, -300.0)), None)
    # the networked plant takes a plain command (and ignores no field it needs)
    q = Plant(scenarios.paper(), PlantOptions())
    q.tick = 0
    q.on_command(_cmd(None), None)
    assert q.u[0] == 48.0
    with pytest.raises(P.ProtocolError, match=r"carries a set-point \(sp\): the plant runs the networked"):
        q.on_command(P.Command(V, 1, 0, 48.0, 0.0, 1, 0, [], 0.0, SetPoint(1.0, 48.0, -3.0, -0.5, -300.0)), None)


def test_a_converter_controller_refuses_a_measurement_without_the_integrator_state():
    c = Controller(scenarios.paper(), ControllerOptions(dg=0, execution="converter"))
    m = P.Measurement(V, 1, 1e-3, 0, 48.0, 10.0, 10.0, 0, 0)
    with pytest.raises(P.ProtocolError, match=r"measurement xi = None .*--execution converter"):
        c.on_meas(m, None)
    with pytest.raises(P.ProtocolError, match=r"xi = nan"):
        c.on_meas(P.Measurement(V, 1, 1e-3, 0, 48.0, 10.0, 10.0, 0, 0, False, float("nan")), None)
    with pytest.raises(P.ProtocolError, match=r"u_now = None \(the converter's command\)"):
        c.on_meas(P.Measurement(V, 1, 1e-3, 0, 48.0, 10.0, 10.0, 0, 0, False, 0.0), None)
    n = Controller(scenarios.paper(), ControllerOptions(dg=0))
    with pytest.raises(P.ProtocolError, match=r"carries xi = 0.1 .* this controller the networked one"):
        n.on_meas(P.Measurement(V, 1, 1e-3, 0, 48.0, 10.0, 10.0, 0, 0, False, 0.1), None)


def test_a_held_converter_takes_commands_again_only_from_a_live_controller():
    """DG 1's controller gone: its converter holds (Telemetry.held); a command of the restarted
    process before its liveliness token (the plant does not wait for it yet) is not applied,
    the hold stays; once it is live its command is applied and the hold contact clears."""
    q = Plant(scenarios.paper(), PlantOptions())
    q.tick = 0
    q.live = {0, 1, 2, 3}
    for k in range(3):
        q.tick = k
        q.on_command(P.Command(V, k, 1, 48.0 + k, 0.0, 1, 0), None)
    q.live.discard(1)
    q.hold(1)
    held = q.u[1]
    assert q.out._held == [False, True, False, False] and held == q.u_avg[1]
    q.tick = 3
    q.on_command(P.Command(V, 3, 1, 60.0, 0.0, 1, 0), None)  # the new process, not live yet
    assert q.u[1] == held and q.out._held[1] and q.counters["commands_before_live"] == 1
    q.live.add(1)
    q.tick = 4
    q.on_command(P.Command(V, 4, 1, 47.0, 0.0, 1, 0), None)
    assert q.u[1] == 47.0 and q.out._held == []
