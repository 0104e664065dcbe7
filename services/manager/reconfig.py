"""The manager's re-design and publication of an epoch (part of ManagerCore).

For the triggers gathered by the worker: a configuration in the contingency table (or
the starting one) gets its certified design at once; any other gets an immediate
reaction (the design in force less the lost/absent links, not re-certified) and the
contingency thread is asked for its certified design, which comes back as a CertDone
event and is published as the next epoch ("certified" phase), answering the triggers
that waited for it.  Every epoch carries a reference lead (docs/theory.md §9) and a
linearised check of what the plant actually runs.
"""

from __future__ import annotations

import time

import numpy as np

from codesign.artifact import Design

from .. import records as R
from ..runtime import log
from .contingency import CertRequest
from .redesign import actual_check, reaction


def _uncertified(d: Design) -> Design:
    """A reaction is never certified for its configuration (its certified design is not in
    the table yet): the gains in force at a new operating point (a new load estimate) are
    marked so too, not only those with links removed."""
    return d.without_links() if d.certified else d


class Reconfigurer:
    """Makes and publishes the re-designs of a ManagerCore (worker thread)."""

    def __init__(self, core):
        self.core = core

    def redesign(self):
        """The re-design of the gathered triggers (worker thread): a configuration in the
        table (or the starting one) gets its certified design at once; any other an
        immediate reaction, and the contingency thread is asked for its certified design."""
        c = self.core
        trig, c.triggers = c.triggers, []
        done, c.cert_done = c.cert_done, []
        orphans, c.orphans = c.orphans, {}
        with c.lock:
            if trig and not any(x.measured for x in trig):
                c.change.refresh()  # a link or a controller: the latest load estimate
            st, est = c.change.state.copy(), c.change.estimate
            lost, absent, last = set(c.lost.lost), c.absent(), c.design
            since = {f"{i}<-{j}": c.lost.lost_since.get((i, j)) for i, j in sorted(lost)}
        if c.redesigner is not None and c.u_mean is not None:
            c.redesigner.u_hold = list(c.u_mean)  # what the plant holds for a silent controller
        if c.redesigner is not None:
            c.redesigner.V_fix = c.sync.fix()  # the nodes a synchronism check holds
        carried = dict(orphans)  # earlier triggers waiting for their certified design
        for d in done:
            carried.update(d.req.also)
            carried[d.req.trigger] = d.req.t_trig
        follow = bool(done) and not trig  # the certified step of earlier triggers: their clocks
        if follow:
            r0 = done[0].req
            tid, reason, t_trig, tick_trig = r0.trigger, r0.reason, r0.t_trig, r0.tick_trig
        else:
            c.book.n_triggers += 1
            tid = c.book.n_triggers
            reason = "; ".join([x.reason for x in trig] + [f"certified re-design for '{d.req.reason}'" for d in done])
            t_trig, tick_trig = trig[-1].t, next((x.tick for x in reversed(trig) if x.tick is not None), None)
        rec = R.Reconfig(epoch=0, reason=reason, activation_tick=None, trigger=tid, lost_links=sorted(map(list, lost)),
                         absent=sorted(absent), tick_trigger=tick_trig, stale_since_tick=since)
        rd = c.redesigner
        if rd is not None and rd.enabled:
            key = rd.key(st, lost, absent, est)
            if rd.gains(key, solve=False) is None and key not in rd.failed:
                if trig and all(x.reason.startswith("links restored") for x in trig) and not done:
                    # a reaction only removes links: it cannot restore one. The epoch in force
                    # stays until the certified design with the restored links comes back
                    c.table.ask(CertRequest(key=key, trigger=tid, reason=reason, t_trig=t_trig,
                                            tick_trig=tick_trig, also=carried))
                    log(c.name, f"'{reason}': the certified re-design is made before any change "
                                "(no reaction restores a link)")
                    return
                rec.phase = "reaction"
                self._publish(rec, {tid: t_trig}, st, absent, lambda: _uncertified(reaction(c.grid, st, last, lost,
                                                                                            absent, rd.u_hold,
                                                                                            rd.V_fix)),
                              method="immediate reaction: links removed by the manager, not re-certified "
                                     "(the certified re-design follows)")
                c.table.ask(CertRequest(key=key, trigger=tid, reason=reason, t_trig=t_trig,
                                           tick_trig=tick_trig, also=carried))
                return
        rec.phase = "certified" if follow else "single"
        ok = self._publish(rec, {**carried, tid: t_trig}, st, absent,
                           lambda: c.redesign_fn(c.grid, st, last, lost_links=lost, absent=absent, estimate=est))
        if ok and follow:
            rec.certify_s = done[0].solve_s
            rec.method = "certified re-design (codesign.pipeline.redesign_without) on the background thread " \
                         "after the reaction"

    def _publish(self, rec: R.Reconfig, answers: dict, st, absent, make, method: str | None = None) -> bool:
        """Make a design (make()) and publish it as the next epoch; False when it failed
        (the design in force stays; the manager says so)."""
        c = self.core
        from dcmg_model.schema import GridError

        t0 = time.monotonic()
        try:
            new = make()
        except (GridError, ValueError, ArithmeticError, np.linalg.LinAlgError) as e:
            c.counters["redesign_failed"] += 1
            log(c.name, f"re-design after '{rec.reason}' failed: {e}; keeping epoch {c.epoch}", "warning")
            c.say((
                f"redesign failed ({e}); keeping the last certified design, epoch {c.epoch}"))
            return False
        rec.solve_s = time.monotonic() - t0
        info = c.redesigner.last_info if (method is None and c.redesigner is not None) else None
        actual = info.actual if info is not None else actual_check(
            c.grid, st, new, [j for j in absent if not st.tripped[j]],
            c.redesigner.u_hold if c.redesigner else c.u_mean)
        rec.certified, rec.covers, rec.actual = new.certified, new.certificate.covers.text(), actual
        rec.method = method or (info.method if info is not None else "redesign_fn")
        if info is not None:
            rec.certify_s, rec.table_solve_s = info.solve_s, info.table_solve_s
        rec.answers, lead = sorted(answers), self._lead(st, absent, new)
        if lead is not None:
            rec.lead = R.LeadRecord(tau=lead.tau, V=lead.V.tolist(), I=lead.I.tolist(), residual=lead.residual)
        from dcmg_model.islands import describe_state

        rec.islands = describe_state(c.grid, st.closed, st.tripped)
        with c.lock:
            a = max(c.tick, c.tick_seen) + c.opts.margin  # from the newest tick the plant has published
            rec.delta_reset = c.book.islands_changed(st.closed)  # a split or a merge: delta restarts at 0
            old = c.book.peers()
            rec.dgs = sorted(c.live) if c.live else list(range(c.N))
            cfgs = c.book.publish(new, a, rec.reason, absent, lead, rec, answers[rec.trigger], answers)
            c.lost.note_links(c.book.peers(), a, old)
        c.send(cfgs)
        c._save_state()
        c.counters["redesigns"] += 1
        if new.certified and c.table is not None:
            c.table.wake.set()  # the contingencies of the new configuration
        act = actual.max_real_eig if actual is not None else None
        log(c.name, f"epoch {c.epoch} after '{rec.reason}': made in {rec.solve_s * 1e3:.0f} ms ({rec.method}; "
                       f"certified {new.certified}; linearised check of the plant as it runs: max Re(eig) "
                       f"{act if act is None else round(act, 4)} 1/s), active at tick {a}")
        return True

    def _lead(self, st, absent, d: Design):
        """The reference lead of a re-design (dcmg_model.equilibrium.reference_lead): from
        the latest telemetry's line currents to the equilibrium of `d` (made for `st`) at
        rate 1/lead_tau; None when off or nothing measured yet.  A line without a meter (NaN
        in the telemetry) is taken at the equilibrium of the design in force."""
        c = self.core
        I_now = c.Il_last
        if not c.opts.lead_tau > 0 or I_now is None:
            return None
        I_now = np.asarray(I_now, float)
        if not np.all(np.isfinite(I_now)):
            I_now = np.where(np.isfinite(I_now), I_now, np.asarray(c.design.equilibrium.I_line, float))
        from dcmg_model.equilibrium import OperatingPoint, reference_lead
        from dcmg_model.schema import GridError

        eq = d.equilibrium
        try:
            op = OperatingPoint(V_r=np.asarray(eq.V_r, float), I_s=float(eq.I_s), I_t=np.asarray(eq.I_t, float),
                                I_line=np.asarray(eq.I_line, float), u_s=np.asarray(eq.u_s, float), residual=0.0,
                                sharing_spread=0.0, cost=0.0, active=~st.gone, closed=st.closed.copy(),
                                loads=st.loads.copy())
            run = ~st.tripped
            run[list(absent)] = False  # no controller: no lead to follow
            return reference_lead(c.grid, op, I_now, c.opts.lead_tau, running=run)
        except (GridError, ValueError) as e:
            log(c.name, f"no reference lead: {e}", "warning")
            return None

