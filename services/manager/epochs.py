"""The manager's book of epochs: the design in force, the per-DG configs built from it,
the record of every reconfiguration and the acknowledgements, the saved state a
restarted manager resumes from.  Pure bookkeeping: no Zenoh, no threads (the manager
holds its lock around every call).

From the design to the wire, one consensus gain k_ij takes these forms: the solver's
numpy matrix (codesign Solution.k) -> the Design's ``global.k`` (JSON artifact, the
manager's design in force) -> the DG's :class:`dcmg_model.local_law.LocalLaw` peers
(``Design.local_law``), which is the Config's ``law`` on the wire and what the
controller steps per tick.
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import msgspec
import numpy as np

from codesign.artifact import Design
from dcmg_model.local_law import LawError, Lead

from .. import protocol as P
from .. import records as R
from .. import security

STATE_FILE = "manager_state.json"  # in --out: the state a restarted manager resumes from
REPORT_FILE = "manager.json"


def sign_config(c: P.Config) -> P.Config:
    """`c` signed with controller c.dg's key when a master key is configured."""
    master = security.load_key()
    if master is None:
        return c
    return security.sign(c, security.derive_key(master, security.controller_identity(c.dg)))


def lead_of(lead, i: int, activation: int) -> Lead | None:
    """DG i's part of a dcmg_model.equilibrium.ReferenceLead, from tick `activation`."""
    if lead is None:
        return None
    return Lead(tick=int(activation), tau=float(lead.tau), V=float(lead.V[i]), I=float(lead.I[i]),
                u=float(lead.u[i]))


class EpochBook:
    """Epochs, configs, reconfiguration records and acks of one manager."""

    def __init__(self, grid, design: Design, h: float, stale_ticks: int):
        self.grid, self.N = grid, grid.N
        self.h, self.stale_ticks = float(h), int(stale_ticks)
        self.design = design
        self.epoch = 1
        self.configs: dict[int, P.Config] = {}
        self.reconfigs: list[R.Reconfig] = []
        self.history: list[R.HistoryEntry] = []
        self.acks: dict[int, dict[str, set]] = {}
        self.clock: dict[int, dict] = {}  # epoch -> monotonic stamps: t_trigger, t_done, t_answers
        self.n_triggers = 0
        self.islands = None  # per DG its island in the epoch in force (islands_changed)
        self.identity = security.manager_identity(0)  # Config.manager (the core sets this manager's)
        self.term = 0  # Config.term: the lease term of this manager (services/manager/lease.py)
        self.lost_of = lambda: set()  # the lost links (i, j) now: DG i watches j (Config.watch)

    # ------------------------------------------------------------ configs
    def make_configs(self, d: Design, epoch: int, activation: int, reason: str, v0=None, absent=(),
                     lead=None, delta_reset: bool = False) -> dict[int, P.Config]:
        """DG i's Config: d.local_law(i) less the links to absent DGs, with its lead;
        delta_reset: the islands changed (every DG restarts its secondary state at 0)."""
        out = {}
        lost = self.lost_of()
        for i in range(self.N):
            law = d.local_law(i, self.h, lead=lead_of(lead, i, activation), drop=absent)
            watch = sorted({j for a, j in lost if a == i and j not in absent and j not in law.peer_js()})
            out[i] = sign_config(P.Config(P.SCHEMA_VERSION, epoch, i, law, int(activation), self.stale_ticks,
                                          None if v0 is None else float(v0[i]), f"{d.formulation}:{epoch}",
                                          reason, manager=self.identity,
                                          delta_reset=bool(delta_reset), term=int(self.term),
                                          watch=watch))
        return out

    def islands_changed(self, closed) -> bool:
        """Whether the islands of the closed lines `closed` differ from those of the epoch in
        force (noted for the next call)."""
        from dcmg_model.islands import labels

        lab = labels(self.grid, np.asarray(closed, bool))
        changed = self.islands is not None and not np.array_equal(lab, self.islands)
        self.islands = lab
        return bool(changed)

    def peers(self) -> dict[int, set[int]]:
        return {i: set(c.law.peer_js()) for i, c in self.configs.items()}

    def start(self, configs: dict[int, P.Config]) -> None:
        self.configs = configs
        self.islands_changed(np.ones(self.grid.L, bool))  # the design's grid: every line closed
        self.history.append(R.HistoryEntry(epoch=1, activation_tick=0, reason="initial",
                                           V_r=list(self.design.equilibrium.V_r)))

    def publish(self, new: Design, activation: int, reason: str, absent, lead, rec: R.Reconfig,
                t_trigger: float, t_answers: dict) -> dict[int, P.Config]:
        """The next epoch: design `new` in force from `activation`; returns its configs."""
        self.epoch += 1
        self.design = new
        self.configs = self.make_configs(new, self.epoch, activation, reason, absent=absent, lead=lead,
                                         delta_reset=rec.delta_reset)
        rec.epoch, rec.activation_tick, rec.reason = self.epoch, activation, reason
        self.reconfigs.append(rec)
        self.clock[self.epoch] = {"t_trigger": t_trigger, "t_done": time.monotonic(), "t_answers": t_answers}
        self.history.append(R.HistoryEntry(epoch=self.epoch, activation_tick=activation, reason=reason,
                                           V_r=list(new.equilibrium.V_r), certified=new.certified))
        return self.configs

    def answer_superseded(self, triggers: dict[int, float]) -> R.Reconfig | None:
        """Earlier triggers ({id: monotonic trigger time}) whose certified re-design was
        superseded by a later change: answered by the epoch in force when that one is certified
        (the configuration they were made for is gone, the one in force is certified); its
        record names them, timed from their trigger to its 'active everywhere'.  None (nothing
        done) when the epoch in force is not certified: a later certified re-design answers them."""
        rc = next((r for r in reversed(self.reconfigs) if r.epoch == self.epoch), None)
        if rc is None or not rc.certified or not triggers:
            return None
        rc.answers = sorted(set(rc.answers or [rc.trigger]) | set(triggers))
        ck = self.clock.setdefault(self.epoch, {})
        ck["t_answers"] = {**(ck.get("t_answers") or {}), **triggers}
        a = self.acks.get(self.epoch)
        if rc.all_active_s is not None and a is not None and a["t"] is not None:
            for k, v in triggers.items():
                rc.all_active_s_by_trigger[str(k)] = max(a["t"] - v, 0.0)
        return rc

    def restart_config(self, i: int, tick: int, u_held: float, V: float, I_t, P_n) -> P.Config | None:
        """DG i's config in force with v0 such that its first command equals the command the
        plant holds for it (bumpless restart, LocalLaw.v_for); None when it cannot be matched."""
        c = self.configs.get(i)
        if c is None:
            return None
        shares = [x / p for x, p in zip(I_t, P_n)]
        try:
            v0 = c.law.v_for(u_held, V, I_t[i], shares, (), tick)
        except LawError:
            return None
        if not math.isfinite(v0):
            return None
        return sign_config(msgspec.structs.replace(c, v0=float(v0), sig=b""))

    # ------------------------------------------------------------ acks
    def ack(self, msg: P.ConfigAck, live: set[int], t: float) -> tuple[R.Reconfig | None, bool]:
        """An acknowledgement (arrived at monotonic t).  Returns (the record completed by it,
        whether the switch was late)."""
        a = self.acks.setdefault(msg.epoch, {"received": set(), "active": set(), "t": None, "tick": None})
        a["received"].add(msg.dg)
        late = bool(msg.active and msg.tick > msg.activation_tick)
        if msg.active:
            a["active"].add(msg.dg)
            a["t"], a["tick"] = t, msg.tick
        rc = next((r for r in self.reconfigs if r.epoch == msg.epoch), None)
        if rc is None or rc.all_active_s is not None:
            return None, late
        return (rc if self._complete(rc, a, live) else None), late

    def recheck(self, live: set[int]) -> list[R.Reconfig]:
        """The records that a controller's leaving completes: every DG still live has switched
        (its 'active' ack came), the one that left never will.  Timed at the last ack."""
        out = []
        for rc in self.reconfigs[-8:]:
            a = self.acks.get(rc.epoch)
            if rc.all_active_s is None and a is not None and self._complete(rc, a, live):
                out.append(rc)
        return out

    def _complete(self, rc: R.Reconfig, a: dict, live) -> bool:
        """Complete rc when every DG it expects that is still live (a controller that left
        after the epoch was published never acknowledges) has acknowledged 'active'."""
        want = set(rc.dgs) & set(live) if live else set(rc.dgs)
        if not want or not a["active"] >= want or a["t"] is None:
            return False
        t = a["t"]
        ck = self.clock.get(rc.epoch, {})
        rc.all_active_s = t - ck.get("t_trigger", t)
        rc.all_active_s_by_trigger = {str(k): t - v for k, v in (ck.get("t_answers") or {}).items()}
        if ck.get("t_done") is not None:
            rc.active_after_redesign_s = t - ck["t_done"]
        rc.ticks = a["tick"]
        return True

    # ------------------------------------------------------------ saved state
    def state(self, ref, lost, band=None) -> R.ManagerState:
        """The saved state: `ref` the manager's view the design was made for, `band` the
        EstimateBand of its load estimate (None before the first)."""
        c0 = next(iter(self.configs.values()))
        return R.ManagerState(
            epoch=self.epoch, activation_tick=c0.activation_tick, reason=c0.reason, design=self.design,
            lost_links=sorted(map(list, lost)),
            ref=R.RefState(Y=ref.loads.Y.tolist(), I=ref.loads.I.tolist(), P=ref.loads.P.tolist(),
                           closed=ref.closed.tolist(), tripped=ref.tripped.tolist(), leaving=ref.leaving.tolist(),
                           estimate=band),
            history=self.history, reconfigs=self.reconfigs, peers={i: sorted(js) for i, js in self.peers().items()})

    def save(self, out, ref, lost, band=None) -> None:
        R.write_atomic(Path(out) / STATE_FILE, self.state(ref, lost, band))

    def resume(self, doc: R.ManagerState, ref) -> set[int]:
        """Take over a saved state (ref: the PlantState to fill); returns the absent DGs."""
        self.design = doc.design
        self.epoch = doc.epoch
        r = doc.ref
        ref.loads.Y[:], ref.loads.I[:], ref.loads.P[:] = r.Y, r.I, r.P
        ref.closed[:], ref.tripped[:], ref.leaving[:] = r.closed, r.tripped, r.leaving
        self.islands = None
        self.islands_changed(ref.closed)  # the islands of the epoch in force
        peers = {int(i): set(js) for i, js in doc.peers.items()}
        k = doc.design.k
        absent = {j for j in range(self.N)
                  if any(k[i, j] != 0.0 and j not in peers.get(i, set()) for i in range(self.N) if i != j)}
        absent = {j for j in absent if all(j not in v for v in peers.values())}
        self.configs = self.make_configs(doc.design, doc.epoch, doc.activation_tick, doc.reason or "resumed",
                                         absent=absent)
        self.history = list(doc.history)
        self.reconfigs = list(doc.reconfigs)
        self.n_triggers = max([rc.trigger for rc in self.reconfigs] + [0])
        return absent

    def report(self, counters, lost, syncs=(), local_stages=()) -> R.ManagerReport:
        return R.ManagerReport(epoch=self.epoch, reconfigs=self.reconfigs, history=self.history,
                               counters=dict(counters), lost_links=sorted(map(list, lost)), syncs=list(syncs),
                               local_stages=list(local_stages))
