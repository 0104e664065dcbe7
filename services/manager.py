"""`dcmg manager`: owns the grid model and the design, distributes per-DG configs,
re-designs on change.

Triggers of a re-design
  * a load change beyond `--threshold` (relative change of a DG's ZIP load
    parameters in the plant telemetry, against the state of the design in force);
  * a line switched (telemetry line states) or a DG tripped;
  * a DG's controller joining or leaving (liveliness `alive/controller/<i>`);
  * a lost link reported by a controller (Status.stale_peers).

The re-design is :func:`redesign` ``(grid, plant_state, last_design, lost_links=,
absent=) -> design`` (run on a worker thread; the control loop never waits for it).
The default re-solves with parameters: the operating point (V_r, I_s, u_s,
I_t_ref) of the present load/line/DG state with the design's gains, the links
that are lost or lead to absent controllers removed (k_ij = 0).  If
`codesign.pipeline` offers ``redesign(grid, plant_state, last_design, ...)``, that
is used instead.  If a re-design fails the last certified design stays in force
and the manager says so (status text and a `redesign_failed` counter).

Switching: configs of epoch e+1 carry activation tick a = (latest plant tick) +
`--margin` ticks; every controller acknowledges receipt, then its switch at a.
The time from the trigger to the last 'active' ack is reported (status value
`reconfig_s`, and `reconfigs` in the final JSON).
"""

from __future__ import annotations

import copy
import json
import math
import sys
import threading
import time
from pathlib import Path

import numpy as np

from . import protocol as P
from . import security
from .runtime import Service, common_args, log, scenario_from_args, zenoh_kw, service_cli

DESIGN_SCHEMA = "dcmg.design/1"
LOST_AFTER_TICKS = 10  # a link reported stale this many plant ticks in a row is lost
STATE_FILE = "manager_state.json"  # in --out: the state a restarted manager resumes from


# ---------------------------------------------------------------- design documents
def design_doc(grid, K0, k, op, *, formulation: str = "robust", graph: str = "soft",
               certificate: dict | None = None) -> dict:
    """A dcmg.design/1 document (plain JSON data) from gains and an operating point.

    For tests whose gains are fixtures: the certificate says "not certified" (valid
    false) and the indices are 0 - nothing here claims a co-design."""
    import msgspec

    N = grid.N
    K0 = np.asarray(K0, float).reshape(N, 3)
    k = np.asarray(k, float).reshape(N, N).copy()
    np.fill_diagonal(k, 0.0)
    gd = msgspec.to_builtins(grid)
    for ln, src in zip(gd["lines"], grid.endpoints()):
        ln["from"], ln["to"] = int(src[0]), int(src[1])
    return {
        "schema": DESIGN_SCHEMA, "grid": gd, "formulation": formulation, "graph": graph,
        "equilibrium": _equilibrium(op),
        "local": [{"K0": list(map(float, K0[i])), "nu": None, "rho": None} for i in range(N)],
        "lines": [{"nu": 0.0, "rho": 0.0} for _ in grid.lines],
        "global": {"k": k.tolist(), "gamma": 0.0, "links": _links(k)},
        "certificate": certificate or {"valid": False, "min_eig": 0.0, "slack_trace": 0.0,
                                       "solver": "none", "status": "fixture gains, not certified"},
        "verification": {"max_real_eig": None, "hinf_norm": None, "sim": {}},
        "timing": {"total_s": 0.0, "solver_s": 0.0},
    }


def _equilibrium(op) -> dict:
    return {"V_r": list(map(float, op.V_r)), "I_s": float(op.I_s), "I_t": list(map(float, op.I_t)),
            "I_line": list(map(float, op.I_line)), "u_s": list(map(float, op.u_s))}


def _links(k) -> list:
    N = k.shape[0]
    return [[int(i), int(j)] for i in range(N) for j in range(N) if i != j and k[i, j] != 0.0]


def read_design(path) -> dict:
    """design.json as a dict (through codesign.artifact.load_design when it exists)."""
    p = Path(path)
    raw = p.read_bytes()
    try:
        from codesign.artifact import load_design  # noqa: F401

        import msgspec

        d = msgspec.to_builtins(load_design(p))
        if isinstance(d, dict):
            return d
    except ImportError:
        pass
    d = json.loads(raw)
    check_design(d, str(path))
    return d


def check_design(d: dict, where: str = "design") -> None:
    if d.get("schema") != DESIGN_SCHEMA:
        raise ValueError(f"{where}: schema = {d.get('schema')!r}, expected {DESIGN_SCHEMA!r}")
    for f in ("equilibrium", "local", "global"):
        if f not in d:
            raise ValueError(f"{where}: missing field {f!r}")
    for f in ("V_r", "u_s", "I_t"):
        if f not in d["equilibrium"]:
            raise ValueError(f"{where}: missing field equilibrium.{f}")


def design_arrays(d: dict):
    """(K0 (N,3), k (N,N), V_r, u_s, I_t_ref) of a design document."""
    K0 = np.array([np.asarray(loc["K0"], float).reshape(3) for loc in d["local"]])
    k = np.asarray(d["global"]["k"], float)
    eq = d["equilibrium"]
    return K0, k, np.asarray(eq["V_r"], float), np.asarray(eq["u_s"], float), np.asarray(eq["I_t"], float)


def law_of(grid, d: dict):
    from dcmg_model.model import HierarchicalLaw

    K0, k, V_r, u_s, I_t = design_arrays(d)
    return HierarchicalLaw(grid, K0, k, V_r, u_s, I_t)


def redesign(grid, plant_state, last_design: dict, lost_links=(), absent=()) -> dict:
    """The re-design interface of the manager (see module doc).  Raises on failure."""
    try:
        from codesign import pipeline  # type: ignore

        fn = getattr(pipeline, "redesign", None)
    except ImportError:
        fn = None
    if fn is not None:
        return fn(grid, plant_state, last_design, lost_links=lost_links, absent=absent)
    from dcmg_model.equilibrium import operating_point

    K0, k, *_ = design_arrays(last_design)
    k = k.copy()
    for i, j in lost_links:
        k[i, j] = 0.0
    for j in absent:
        k[:, j] = 0.0
        k[j, :] = 0.0
    op = operating_point(grid, plant_state.loads, plant_state.closed, ~plant_state.tripped)
    d = copy.deepcopy(last_design)  # gains, indices and certificate of the last design
    d["equilibrium"] = _equilibrium(op)
    d["global"]["k"] = k.tolist()
    d["global"]["links"] = _links(k)
    if lost_links or absent:  # the gains changed: the old certificate no longer covers them
        c = d.setdefault("certificate", {})
        c["valid"] = False
        c["status"] = (str(c.get("status", "")) + "; links removed by the manager "
                       f"(lost {sorted(map(list, lost_links))}, absent {sorted(absent)}), not re-certified")
    return d


# ---------------------------------------------------------------- the service
class Manager(Service):
    role = "manager"

    def __init__(self, scenario, design: dict, *, period: float = 1e-3, margin: int = 50,
                 threshold: float = 0.05, redesign_initial: bool = False, auto_redesign: bool = True,
                 stale_ticks: int = 3, connect: str | None = None, redesign_fn=None,
                 out: str | None = None, listen: str | None = None, mesh=(), mesh_size=None,
                 resume: bool = False):
        super().__init__(scenario.grid.name, None, connect, listen=listen, mesh=mesh, mesh_size=mesh_size)
        self.scenario = scenario
        self.grid = scenario.grid
        self.N = self.grid.N
        self.h = period
        self.margin = margin
        self.threshold = threshold
        self.auto = auto_redesign
        self.stale_ticks = stale_ticks
        self.redesign_fn = redesign_fn or redesign
        self.out = out
        self.lock = threading.RLock()
        self.trigger = threading.Event()
        self.reasons: list[str] = []
        self.tick = -1
        self.epoch = 1
        self.live: set[int] = set()
        self.lost_links: set[tuple[int, int]] = set()
        self.suspect: set[tuple[int, int]] = set()
        self.stale_since: dict[tuple[int, int], int] = {}  # link -> first tick reported stale
        self.stale_reports: dict[tuple[int, int], int] = {}  # link -> reports naming it in a row
        self.acks: dict[int, dict] = {}
        self.reconfigs: list[dict] = []
        self.history: list[dict] = []
        from dcmg_model.model import PlantState, steady_state

        st = PlantState.initial(scenario)
        if redesign_initial and not (resume and out and (Path(out) / STATE_FILE).exists()):
            design = self.redesign_fn(self.grid, st, design)
        self.design = design
        self.ref_state = st.copy()  # the plant state the design in force was made for
        self.plant_state = st.copy()
        law = law_of(self.grid, design)
        law.set_active(st.active)
        self.x0 = steady_state(self.grid, st, law)
        self.configs = self._configs(design, epoch=1, activation=0, reason="initial",
                                     v0=self.x0[2 * self.N:3 * self.N])
        self.history.append({"epoch": 1, "activation_tick": 0, "reason": "initial",
                             "V_r": design["equilibrium"]["V_r"]})
        self.seen_ctl: set[int] = set()
        self.resumed = False
        if resume and out and (Path(out) / STATE_FILE).exists():
            self._resume(Path(out) / STATE_FILE)
        from dcmg_model.network import arrays as grid_arrays

        self._nominal = grid_arrays(self.grid)
        self._last_key = None
        self.plant_done = False
        if self.auto:  # warm up (imports, caches) so that the first re-design is fast
            try:
                self.redesign_fn(self.grid, st.copy(), design)
            except Exception:  # noqa: BLE001 - a failing warm-up is reported when it matters
                pass

    # ------------------------------------------------------------ saved state (restart)
    def _save_state(self):
        """manager_state.json in --out: what a restarted manager needs to take over (the
        design and epoch in force, its activation tick, lost links, the reference state)."""
        if not self.out:
            return
        with self.lock:
            c0 = next(iter(self.configs.values()))
            doc = {"epoch": self.epoch, "activation_tick": c0.activation_tick, "reason": c0.reason,
                   "design": self.design, "lost_links": sorted(map(list, self.lost_links)),
                   "ref": {"Y": self.ref_state.loads.Y.tolist(), "I": self.ref_state.loads.I.tolist(),
                           "P": self.ref_state.loads.P.tolist(), "closed": self.ref_state.closed.tolist(),
                           "tripped": self.ref_state.tripped.tolist()},
                   "history": self.history, "reconfigs": [{k: v for k, v in r.items() if k != "t_trigger"}
                                                          for r in self.reconfigs],
                   "peers": {c.dg: [p.j for p in c.peers] for c in self.configs.values()}}
        d = Path(self.out)
        d.mkdir(parents=True, exist_ok=True)
        tmp = d / (STATE_FILE + ".tmp")
        tmp.write_text(json.dumps(doc))
        tmp.replace(d / STATE_FILE)

    def _resume(self, path):
        doc = json.loads(Path(path).read_text())
        self.design = doc["design"]
        self.epoch = int(doc["epoch"])
        self.lost_links = {tuple(l) for l in doc.get("lost_links", [])}
        r = doc["ref"]
        st = self.ref_state
        st.loads.Y[:] = r["Y"]
        st.loads.I[:] = r["I"]
        st.loads.P[:] = r["P"]
        st.closed[:] = r["closed"]
        st.tripped[:] = r["tripped"]
        self.plant_state = st.copy()
        peers = {int(i): set(js) for i, js in doc.get("peers", {}).items()}
        K0, k, *_ = design_arrays(self.design)
        absent = {j for j in range(self.N)
                  if any(k[i, j] != 0.0 and j not in peers.get(i, set()) for i in range(self.N) if i != j)}
        absent = {j for j in absent if all(j not in v for v in peers.values())}
        self.configs = self._configs(self.design, self.epoch, int(doc["activation_tick"]),
                                     doc.get("reason", "resumed"), absent=absent)
        self.history = doc.get("history", self.history)
        self.reconfigs = doc.get("reconfigs", [])
        for rc in self.reconfigs:
            rc.setdefault("t_trigger", 0.0)
        self.resumed = True
        self.counters["resumed"] += 1
        log(self.name, f"resumed from {path}: epoch {self.epoch}, lost links {sorted(self.lost_links)}")

    def _configs(self, d, epoch, activation, reason, v0=None, absent=()):
        K0, k, V_r, u_s, I_t = design_arrays(d)
        from dcmg_model.network import arrays as grid_arrays

        P_n = grid_arrays(self.grid).P_n
        out = {}
        for i in range(self.N):
            peers = [P.Peer(int(j), float(k[i, j])) for j in range(self.N)
                     if j != i and k[i, j] != 0.0 and j not in absent]
            out[i] = P.Config(P.SCHEMA_VERSION, epoch, i, list(map(float, K0[i])), float(V_r[i]),
                              float(u_s[i]), float(I_t[i]), float(P_n[i]), peers, int(activation),
                              self.h, self.stale_ticks,
                              None if v0 is None else float(v0[i]),
                              f"{d.get('formulation', '')}:{epoch}", reason,
                              manager=security.expected_manager())
        master = security.load_key()  # the manager holds the master key; controller i holds K_i
        if master is not None:
            out = {i: security.sign(c, security.derive_key(master, security.controller_identity(i)))
                   for i, c in out.items()}
        return out

    # ------------------------------------------------------------ setup
    def setup(self):
        import zenoh

        k = self.keys
        s = self.session
        self.q_design = s.declare_queryable(k.design, self.on_query_design)
        self.q_init = s.declare_queryable(k.init, self.on_query_init)
        self.q_config = s.declare_queryable(f"{k.base}/config/*", self.on_query_config)
        self.pub_cfg = {i: s.declare_publisher(k.config(i), congestion_control=zenoh.CongestionControl.BLOCK)
                        for i in range(self.N)}
        self.subscribe(k.telemetry, P.Telemetry, self.on_telemetry)
        self.subscribe(f"{k.base}/ack/*", P.ConfigAck, self.on_ack)
        self.subscribe(f"{k.base}/status/controller/*", P.Status, self.on_status)
        self.subscribe(k.status("plant"), P.Status, self.on_plant_status)
        self.live_sub = s.liveliness().declare_subscriber(k.alive("controller", "*"),
                                                         self.on_liveliness, history=True)
        self._zenoh = zenoh
        self.worker = threading.Thread(target=self._worker, name="redesign", daemon=True)
        self.worker.start()
        for c in self.configs.values():
            self.pub_cfg[c.dg].put(P.encode(c))
        self._save_state()
        self.declare_alive()

    def on_query_design(self, query):
        with self.lock:
            payload = json.dumps(self.design).encode()
        query.reply(self.keys.design, payload)

    def on_query_init(self, query):
        msg = P.InitialState(P.SCHEMA_VERSION, list(map(float, self.x0)), 1, self.h,
                             self.design.get("formulation", ""))
        query.reply(self.keys.init, P.encode(msg))

    def on_query_config(self, query):
        try:
            i = P.Keys.last_index(query.key_expr)
        except P.ProtocolError:
            return
        with self.lock:
            c = self.configs.get(i)
            # a restarted controller gets the config in force now, to activate at once
            if c is not None:
                query.reply(self.keys.config(i), P.encode(c))

    # ------------------------------------------------------------ inputs
    def on_telemetry(self, msg: P.Telemetry, sample):
        N, L = self.N, self.grid.L
        if len(msg.Y) != N or len(msg.closed) != L or len(msg.tripped) != N:
            raise P.ProtocolError(f"telemetry sizes Y {len(msg.Y)}, closed {len(msg.closed)} "
                                  f"do not match N = {N}, L = {L}")
        with self.lock:
            self.tick = msg.tick
            key = (msg.Y, msg.I, msg.P, msg.closed, msg.tripped)
            if key == self._last_key:
                return  # nothing changed since the last sample
            self._last_key = key
            st = self.plant_state
            st.loads.Y[:] = msg.Y
            st.loads.I[:] = msg.I
            st.loads.P[:] = msg.P
            st.closed[:] = msg.closed
            st.tripped[:] = msg.tripped
            if not self.auto:
                return
            why = self._changed(st)
            if why:
                self.reasons.append(why)
                self.ref_state = st.copy()  # the next change is measured from here
                self._t_trigger = time.monotonic()
                self._tick_trigger = msg.tick
                self.trigger.set()

    def _changed(self, st) -> str:
        ref = self.ref_state
        if not np.array_equal(st.closed, ref.closed):
            l = int(np.nonzero(st.closed != ref.closed)[0][0])
            return f"line {self.grid.lines[l].name} {'closed' if st.closed[l] else 'opened'}"
        if not np.array_equal(st.tripped, ref.tripped):
            i = int(np.nonzero(st.tripped != ref.tripped)[0][0])
            return f"DG {self.grid.dgs[i].name} {'tripped' if st.tripped[i] else 'joined'}"
        a = self._nominal
        for f, nom in (("Y", a.Y), ("I", a.I), ("P", a.P)):
            d = np.abs(getattr(st.loads, f) - getattr(ref.loads, f))
            scale = np.maximum(np.abs(nom), 1e-12)
            if np.any(d > self.threshold * scale):
                i = int(np.argmax(d / scale))
                return f"load {f} at {self.grid.dgs[i].name} changed by {d[i] / scale[i]:.0%} of nominal"
        return ""

    def on_liveliness(self, sample):
        try:
            i = P.Keys.last_index(sample.key_expr)
        except P.ProtocolError:
            return
        import zenoh

        put = sample.kind == zenoh.SampleKind.PUT
        with self.lock:
            if put:
                rejoin = i in self.seen_ctl and i not in self.live
                self.live.add(i)
                self.seen_ctl.add(i)
                self.counters["controller_joined"] += 1
                if rejoin and self.auto:
                    self.reasons.append(f"controller {i} joined")
                    self._t_trigger = time.monotonic()
                    self.trigger.set()
            else:
                self.live.discard(i)
                self.counters["controller_left"] += 1
                log(self.name, f"controller {i} left (liveliness)")
                if self.auto:
                    self.reasons.append(f"controller {i} left")
                    self._t_trigger = time.monotonic()
                    self.trigger.set()

    def on_plant_status(self, msg: P.Status, sample):
        if msg.text == "done":
            self.plant_done = True  # the run is over: leaving controllers are no news

    def on_status(self, msg: P.Status, sample):
        if msg.role != "controller" or not 0 <= msg.dg < self.N:
            return
        with self.lock:
            now_stale = {(msg.dg, j) for j in msg.stale_peers if 0 <= j < self.N}
            # a link is lost when its listener has reported it stale continuously for at
            # least LOST_AFTER_TICKS plant ticks (judged on the reports' ticks, not on wall
            # time: a passing burst of lost samples, e.g. 4 in a row at 10 % loss, is not a
            # lost link, however slowly a busy machine runs the ticks)
            # (or named in two reports at the same tick: the ticks are not advancing)
            since, nrep = self.stale_since, self.stale_reports
            for l in [l for l in since if l[0] == msg.dg and l not in now_stale]:
                del since[l]
                nrep.pop(l, None)
            for l in now_stale:
                since.setdefault(l, msg.tick)
                nrep[l] = nrep.get(l, 0) + 1
            confirmed = {l for l in now_stale if msg.tick - since[l] >= LOST_AFTER_TICKS
                         or (nrep[l] >= 2 and msg.tick == since[l])}
            new = confirmed - self.lost_links
            if new and self.auto and msg.tick > 0:
                self.lost_links |= new
                self.reasons.append(f"lost links {sorted(new)}")
                self._t_trigger = time.monotonic()
                self.trigger.set()

    def on_ack(self, msg: P.ConfigAck, sample):
        with self.lock:
            a = self.acks.setdefault(msg.epoch, {"received": set(), "active": set()})
            a["received"].add(msg.dg)
            if msg.active:
                a["active"].add(msg.dg)
                if msg.tick > msg.activation_tick:
                    self.counters["late_switches"] += 1
            rc = next((r for r in self.reconfigs if r["epoch"] == msg.epoch), None)
            if rc is not None and rc.get("all_active_s") is None:
                need = set(rc["dgs"]) & (self.live | set(rc["dgs"]))
                if a["active"] >= need:
                    rc["all_active_s"] = time.monotonic() - rc["t_trigger"]
                    rc["ticks"] = msg.tick
                    log(self.name, f"epoch {msg.epoch} active at every DG "
                                   f"{rc['all_active_s'] * 1e3:.0f} ms after '{rc['reason']}'")

    # ------------------------------------------------------------ re-design
    def _worker(self):
        from dcmg_model.schema import GridError

        while not self.stop.is_set():
            if not self.trigger.wait(0.1):
                continue
            time.sleep(0.002)  # gather simultaneous changes
            with self.lock:
                self.trigger.clear()
                reason = "; ".join(self.reasons)
                self.reasons = []
                st = self.plant_state.copy()
                lost = set(self.lost_links)
                absent = set(range(self.N)) - self.live
                last = self.design
                t_trig = getattr(self, "_t_trigger", time.monotonic())
            if self.plant_done or self.stop.is_set():
                continue
            t0 = time.monotonic()
            try:
                new = self.redesign_fn(self.grid, st, last, lost_links=lost, absent=absent)
                check_design(new, "re-design")
                law = law_of(self.grid, new)  # noqa: F841 - validates the arrays
            except (GridError, ValueError, ArithmeticError, np.linalg.LinAlgError) as e:
                self.counters["redesign_failed"] += 1
                log(self.name, f"re-design after '{reason}' failed: {e}; keeping epoch {self.epoch}")
                self.publish_status(self.status_msg(self.tick, self.epoch,
                                                    text=f"redesign failed ({e}); keeping the last "
                                                         f"certified design, epoch {self.epoch}"))
                continue
            solve_s = time.monotonic() - t0
            with self.lock:
                self.epoch += 1
                a = self.tick + self.margin
                self.design = new
                self.configs = self._configs(new, self.epoch, a, reason, absent=absent)
                dgs = sorted(self.live) if self.live else list(range(self.N))
                self.reconfigs.append({"epoch": self.epoch, "reason": reason, "activation_tick": a,
                                       "t_trigger": t_trig, "solve_s": solve_s, "dgs": dgs,
                                       "certified": bool((new.get("certificate") or {}).get("valid")),
                                       "lost_links": sorted(map(list, lost)), "absent": sorted(absent),
                                       "all_active_s": None, "tick_trigger": getattr(self, "_tick_trigger", None)})
                self.history.append({"epoch": self.epoch, "activation_tick": a, "reason": reason,
                                     "V_r": new["equilibrium"]["V_r"]})
                cfgs = list(self.configs.values())
            for c in cfgs:
                self.pub_cfg[c.dg].put(P.encode(c))
            try:
                self._save_state()
            except OSError as e:
                log(self.name, f"could not save the state: {e}")
            self.counters["redesigns"] += 1
            log(self.name, f"epoch {self.epoch} after '{reason}': solved in {solve_s * 1e3:.0f} ms, "
                           f"active at tick {a}")

    def loop_once(self):
        with self.lock:
            last = self.reconfigs[-1] if self.reconfigs else {}
            vals = {"reconfig_s": float(last.get("all_active_s") or -1.0),
                    "live": float(len(self.live))}
            msg = self.status_msg(self.tick, self.epoch, values=vals,
                                  text=f"epoch {self.epoch}, lost links {sorted(self.lost_links)}")
        self.publish_status(msg)

    def finish(self):
        if self.out:
            d = Path(self.out)
            d.mkdir(parents=True, exist_ok=True)
            with self.lock:
                rec = [{k: v for k, v in r.items() if k != "t_trigger"} for r in self.reconfigs]
                (d / "manager.json").write_text(json.dumps(
                    {"epoch": self.epoch, "reconfigs": rec, "history": self.history,
                     "counters": dict(self.counters), "lost_links": sorted(map(list, self.lost_links))},
                    indent=2))
                (d / "design.json").write_text(json.dumps(self.design, indent=2))


def _args(p):
    common_args(p)
    p.add_argument("--design", default=None, help="design.json (schema dcmg.design/1)")
    p.add_argument("--period", type=float, default=1e-3, help="control period h [s]")
    p.add_argument("--margin", type=int, default=50, help="activation tick margin [ticks]")
    p.add_argument("--threshold", type=float, default=0.05,
                   help="relative load change that triggers a re-design")
    p.add_argument("--stale-ticks", type=int, default=3, help="a share older than this is stale")
    p.add_argument("--redesign-initial", action="store_true",
                   help="re-choose the operating point for the initial load state")
    p.add_argument("--no-redesign", action="store_true", help="never re-design (fixed design)")
    p.add_argument("--out", default=None, help="write manager.json and the last design.json here")
    p.add_argument("--resume", action="store_true",
                   help=f"take over from {STATE_FILE} in --out if it exists (a restarted manager)")



def initial_design(scenario, path: str | None) -> dict:
    if path:
        return read_design(path)
    try:
        from codesign import pipeline  # type: ignore

        fn = getattr(pipeline, "design", None)
    except ImportError:
        fn = None
    if fn is None:
        raise SystemExit("dcmg manager: --design FILE is needed (codesign.pipeline.design is not available)")
    import msgspec

    d = fn(scenario)
    return d if isinstance(d, dict) else msgspec.to_builtins(d)



def run(ns) -> int:
    """Run with parsed arguments (`dcmg manager` calls this)."""
    sc = scenario_from_args(ns)
    d = initial_design(sc, ns.design)
    return Manager(sc, d, period=ns.period, margin=ns.margin, threshold=ns.threshold,
                   redesign_initial=ns.redesign_initial, auto_redesign=not ns.no_redesign,
                   stale_ticks=ns.stale_ticks, **zenoh_kw(ns), out=ns.out,
                   resume=getattr(ns, "resume", False)).run()


add_parser, main = service_cli('manager', 'topology manager (a Zenoh service)', __doc__, _args, run)


if __name__ == "__main__":
    sys.exit(main())
