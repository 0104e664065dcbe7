"""The option Structs of services/options.py: argparse built from them, to_argv round trips
(also through each service's own parser), clear errors naming the flag and the value, help
text for every option and the defaults in --help; the launcher's restart on options."""

import argparse
import sys

import msgspec
import pytest

from services import options as O

from .conftest import ENV

ALL = [O.PlantOptions, O.ControllerOptions, O.ManagerOptions, O.RecorderOptions,
       O.MonitorOptions, O.DashboardOptions, O.RouterOptions, O.UpOptions, O.DrillOptions]

ZEN = O.ZenohOptions(connect="tcp/127.0.0.1:7999", listen="tcp/127.0.0.1:7998",
                     mesh="tcp/127.0.0.1:7997,tcp/127.0.0.1:7996", mesh_size=5, client=True)
SCEN = O.ScenarioOptions(name="random", n=6, seed=-3)  # a negative value: --seed=-3

# one instance per Struct with (nearly) every option away from its default
CHANGED = {
    O.PlantOptions: O.PlantOptions(
        scenario=SCEN, zenoh=ZEN, mode="realtime", period=2e-3, duration=1.5, substeps=3,
        timeout=0.25, wait_start=False, stats_out="/tmp/s.json", telemetry_every=7,
        trace_batch=10, rt_priority=20, sensor_noise="off", sensor_seed=4, design="d.json",
        execution="converter", primary_steps=20),
    O.ControllerOptions: O.ControllerOptions(
        scenario=SCEN, zenoh=ZEN, dg=3, mode="realtime", peer_timeout=0.125, log_every=9,
        transfer="integrator", transfer_ticks=0, rt_priority=5, execution="converter", local_stages="dg"),
    O.ManagerOptions: O.ManagerOptions(
        scenario=SCEN, zenoh=ZEN, design="d.json", period=5e-4, margin=7, threshold=0.1,
        lead_tau=0.0, load_settle_ticks=0, stale_ticks=4, redesign_initial=True, redesign=False,
        out="/tmp/m", precompute_s=0.5, contingencies="none", background="links, dgs",
        resume=True, sync_dv=0.01, sync_hold_s=0.2, sync_timeout_s=2.0, manager_id=3, standby_grace_s=2.0,
        local_stages="dg", local_timeout_s=5.0),
    O.RecorderOptions: O.RecorderOptions(scenario=SCEN, zenoh=ZEN, out="/tmp/r",
                                         streams="trace,log"),
    O.MonitorOptions: O.MonitorOptions(scenario=SCEN, zenoh=ZEN, every=0.25, once=True, wait=0.0),
    O.DashboardOptions: O.DashboardOptions(scenario=SCEN, listen="[::1]:8051", connect="tcp/127.0.0.1:7999",
                                           every=0.5),
    O.RouterOptions: O.RouterOptions(config="r.json5", listen=("tcp/0.0.0.0:1", "tcp/0.0.0.0:2"),
                                     connect=("tls/a:3",), probe=True, liveliness="dcmg/**",
                                     timeout=1.0),
    O.UpOptions: O.UpOptions(
        scenario=SCEN, design="d.json", mode="realtime", duration=2.0, period=2e-3, out="/tmp/u",
        listen="tcp/127.0.0.1:1", connect="tcp/127.0.0.1:2", monitor=True, dashboard="127.0.0.1:8051",
        record="essential",
        redesign=False, redesign_initial=True, margin=0, timeout=1.0, start_timeout=5.0,
        wall_timeout=9.0, rt_priority=1, sensor_noise="off", sensor_seed=5, managers=2,
        wrap=("plant=ip netns exec h1", "controller/0=env A='x y' nice"), links="router",
        execution="converter", primary_steps=50, local_stages="dg"),
    O.DrillOptions: O.DrillOptions(drill="link-drop", out="/tmp/d", mode="realtime", period=2e-3,
                                   listen="tcp/127.0.0.1:3", timeout=1.0, rt_priority=2, list=True,
                                   sensor_noise="off", all=True, connect="tls/10.0.0.1:7447",
                                   wrap=("manager=ip netns exec h2",), chaos=3, faults=2, grid="islands8",
                                   execution="converter", primary_steps=20),
}

# the modules whose add_parser(subparsers) is the service's own command line
MODULES = {O.PlantOptions: "plant", O.ControllerOptions: "controller", O.ManagerOptions: "manager",
           O.RecorderOptions: "recorder", O.MonitorOptions: "monitor", O.DashboardOptions: "dashboard",
           O.RouterOptions: "router",
           O.UpOptions: "launcher", O.DrillOptions: "drill"}


def _parse(cls, argv):
    return O.from_namespace(cls, O.parser_for(cls).parse_args(argv))


def _help(cls) -> str:
    return " ".join(O.parser_for(cls, prog="x").format_help().split())


@pytest.mark.parametrize("cls", ALL, ids=lambda c: c.__name__)
def test_every_option_changed_round_trips(cls):
    opts = O.validate(CHANGED[cls])
    changed = {lf.path for lf in O.leaves(cls)
               if lf.default is msgspec.NODEFAULT or O._get(opts, lf.path) != lf.default}
    assert changed == {lf.path for lf in O.leaves(cls)}, "CHANGED must change every option"
    assert _parse(cls, O.to_argv(opts)) == opts


@pytest.mark.parametrize("cls", ALL, ids=lambda c: c.__name__)
def test_defaults_give_an_empty_command_line(cls):
    required = {O.ControllerOptions: {"dg": 0}, O.RecorderOptions: {"out": "o"}}.get(cls, {})
    opts = cls(**required)
    argv = O.to_argv(opts)
    assert len(argv) == 2 * len(required)
    assert _parse(cls, argv) == opts


@pytest.mark.parametrize("cls", ALL, ids=lambda c: c.__name__)
def test_the_services_own_parser_accepts_to_argv(cls):
    """The command line the launcher builds parses with the service's own parser (whether
    it is built from the Struct or still by hand) to the same options."""
    import importlib

    mod = importlib.import_module(f"services.{MODULES[cls]}")
    sub = argparse.ArgumentParser().add_subparsers()
    p = mod.add_parser(sub)
    if cls is O.DrillOptions:  # drill.add_parser adds `fault` first, returns `drill`
        p = sub.choices["drill"]
    opts = CHANGED[cls]
    ns = p.parse_args(O.to_argv(opts))
    assert O.from_namespace(cls, ns) == opts


@pytest.mark.parametrize("cls, argv, flag, value", [
    (O.PlantOptions, ["--period", "-1"], "--period", "-1"),
    (O.ManagerOptions, ["--period=-1"], "--period", "-1"),
    (O.UpOptions, ["--period", "0"], "--period", "0"),
    (O.PlantOptions, ["--mode", "fast"], "--mode", "fast"),
    (O.ControllerOptions, ["--dg", "0", "--transfer", "ramp"], "--transfer", "ramp"),
    (O.ControllerOptions, ["--dg", "-2"], "--dg", "-2"),
    (O.PlantOptions, ["--rt-priority", "100"], "--rt-priority", "100"),
    (O.PlantOptions, ["--mesh-size", "-1"], "--mesh-size", "-1"),
    (O.ManagerOptions, ["--contingencies", "links,foo"], "--contingencies", "links,foo"),
    (O.MonitorOptions, ["--every", "x"], "--every", "x"),
    (O.DashboardOptions, ["--listen", "localhost"], "--listen", "localhost"),
    (O.DashboardOptions, ["--listen", "127.0.0.1:http"], "--listen", "127.0.0.1:http"),
    (O.UpOptions, ["--dashboard", "8050"], "--dashboard", "8050"),
])
def test_bad_value_names_flag_and_value(capsys, cls, argv, flag, value):
    with pytest.raises(SystemExit) as e:
        O.parse(cls, argv, prog="dcmg x")
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert e.value.code == 2 and f"argument {flag}" in err and value in err, err


def test_validate_names_the_flag():
    with pytest.raises(O.OptionsError, match=r"argument --period: invalid value -1\.0"):
        O.validate(O.PlantOptions(period=-1.0))
    with pytest.raises(O.OptionsError, match=r"argument --mesh-size: invalid value -4"):
        O.validate(O.ManagerOptions(zenoh=O.ZenohOptions(mesh_size=-4)))
    with pytest.raises(O.OptionsError, match="argument --mode: invalid value 'fast'"):
        O.validate(O.UpOptions(mode="fast"))


def test_service_cli_exits_2_on_a_bad_value(capsys):
    from services import monitor

    with pytest.raises(SystemExit) as e:
        monitor.main(["--wait", "-1"])
    err = capsys.readouterr().err
    assert e.value.code == 2 and "argument --wait: invalid value -1.0" in err


@pytest.mark.parametrize("cls", ALL, ids=lambda c: c.__name__)
def test_every_option_has_help_and_its_default_in_help(cls):
    text = _help(cls)
    for lf in O.leaves(cls):
        assert lf.help.strip(), f"{cls.__name__}.{'.'.join(lf.path)} has no help text"
        shown = lf.flag in text
        assert shown != bool(lf.extra.get("hidden")), lf.flag
        if shown and lf.tp is not bool and lf.default not in (None, "", (), msgspec.NODEFAULT):
            assert f"(default: {lf.default})" in text, (lf.flag, text)


def test_hidden_options_are_accepted():
    opts = _parse(O.ControllerOptions, ["--dg", "1", "--mesh", "a,b", "--mesh-size", "2"])
    assert opts.zenoh.mesh == "a,b" and opts.zenoh.mesh_size == 2
    assert "--mesh-size" not in _help(O.ControllerOptions)


def test_single_defaults():
    """The defaults shared by several services are one value."""
    assert O.PlantOptions().period == O.ManagerOptions().period == O.UpOptions().period == O.PERIOD
    assert O.PlantOptions().timeout == O.UpOptions().timeout == O.DrillOptions().timeout


def test_old_style_namespace():
    """from_namespace reads a hand-written parser's Namespace: no_x for a negated bool x,
    absent attributes at their defaults."""
    ns = argparse.Namespace(scenario="paper", n=None, seed=None, no_redesign=True, period=0.002)
    opts = O.from_namespace(O.ManagerOptions, ns)
    assert opts.redesign is False and opts.period == 0.002 and opts.margin == 50


def test_kinds():
    assert O.kinds("links, dgs") == ("links", "dgs") and O.kinds("none") == ()
    with pytest.raises(O.OptionsError):
        O.kinds("links,foo")


def test_launcher_up_args_are_up_options():
    from services import launcher

    p = argparse.ArgumentParser()
    launcher._args(p)
    opts = O.from_namespace(O.UpOptions, p.parse_args(O.to_argv(CHANGED[O.UpOptions])))
    assert opts == CHANGED[O.UpOptions]


def test_restart_works_on_options(tmp_path):
    """Supervisor.restart of a service started from options: the same endpoint and --mesh
    (the children before it: each pair is linked by the later child, which zenoh keeps
    reconnecting), --mesh-size = the mesh children running now (one that has exited is not
    waited for), the extra flags parsed as its options."""
    from services.launcher import Supervisor

    sleep = [sys.executable, "-c", "import time; time.sleep(30)"]
    sup = Supervisor(tmp_path / "logs", env=ENV)
    try:
        # `python -m services.options` exits at once: only the command lines matter here
        m = O.ManagerOptions(zenoh=O.ZenohOptions(listen="tcp/127.0.0.1:1", mesh="tcp/127.0.0.1:2",
                                                   mesh_size=3))
        sup.spawn("plant", [*sleep, "--listen", "tcp/127.0.0.1:2"])
        sup.spawn("monitor", [*sleep, "--listen", "tcp/127.0.0.1:3"])
        gone = sup.spawn("recorder", [sys.executable, "-c", "pass", "--listen", "tcp/127.0.0.1:4"])
        sup.spawn("dashboard", [*sleep])  # not a mesh member (no --listen)
        gone.proc.wait(20)
        c = sup.spawn_service("manager", "options", m)
        assert c.argv == [sys.executable, "-m", "services.options", *O.to_argv(m)]
        c2 = sup.restart("manager", ["--resume"])
        assert c2.opts == msgspec.structs.replace(
            m, resume=True, zenoh=msgspec.structs.replace(m.zenoh, mesh_size=2))
        assert c2.argv[3:] == O.to_argv(c2.opts) and c2.module == "options"
        # a client of the router (--links router) keeps its options as they are
        cl = O.ManagerOptions(zenoh=O.ZenohOptions(connect="tcp/127.0.0.1:9", client=True))
        sup.spawn_service("manager/1", "options", cl)
        assert sup.restart("manager/1").opts == cl
    finally:
        sup.stop_all(grace=5.0)
