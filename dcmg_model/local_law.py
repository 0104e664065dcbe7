"""The local law of one DG: the one place where the per-DG controller is written.

Contract of the secondary layer (issue 11 item 3; shared with codesign/secondary.py, C2):
per DG i a secondary state delta_i [V], a shift of its voltage reference, driven by the
sharing disagreement on its secondary links (kappa_ij >= 0 [V/s per A/kW], symmetric
kappa_ij = kappa_ji, ``LocalLaw.sec``)::

    d delta_i/dt = - sum_j kappa_ij (s_i - s_j)         s_i = I_ti / P_ni  (Eq:secondary)

and delta_i enters both the primary error and the integrator: V_r,i -> V_r,i + delta_i.
With symmetric kappa, sum_i delta_i is conserved on every connected component of the
secondary graph (0 from a zero start): the unweighted average of the voltage references
stays the manager's; at an equilibrium s_i = s_j on every secondary link.  The form is the
default of the brief (no P_n weighting; docs/theory.md "Secondary layer").

Per DG i, from its own measurements V_i, I_ti, its integrator state v_i, its secondary
state delta_i and the shares s_j = I_tj/P_nj of the peers it listens to (Eq:Controller,
Eq:ControllerG, Eq:error, Eq:secondary)::

    u_i     = u_s,i + k_V (V_i - V_r,i - delta_i) + k_I (I_ti - I_t_ref,i) + k_v v_i
              + sum_j k_ij (s_i - s_j)                        s_i = I_ti / P_ni
              + f(k) (lead.u - k_V lead.V - k_I lead.I)       reference lead (theory §9)
              + transfer(k)                                   bumpless transfer (drills.md)
    v_i(k+1)     = v_i(k) + h (V_i - V_r,i - delta_i - f(k) lead.V)   forward Euler of Eq:error
    delta_i(k+1) = delta_i(k) - h sum_j kappa_ij (s_i - s_j)          forward Euler of Eq:secondary

with f(k) = exp(-(k - lead.tick) h / lead.tau) from the lead's tick on (0 before it,
and no lead at all when ``lead`` is None).  A peer in `skip` (a stale share, a gone
peer) has its terms dropped, consensus and secondary, as if k_ij = kappa_ij = 0 for that
tick.  A DG out of service (``active`` False) keeps its integrator and its delta frozen
(and so does a DG whose controller is absent: nothing steps them).  Without ``sec``
(the default) delta stays at its value (0) and the law is exactly the primary one.

:class:`LocalLaw` is a frozen msgspec Struct: the same object is built from a design
(``codesign.artifact.Design.local_law``, ``HierarchicalLaw.local``), travels on the wire
inside the manager's Config, is stepped per tick by the controller (plain floats, no
numpy: ~2 us a tick) and by the offline ZOH simulation, and is inverted for bumpless
starts (:meth:`LocalLaw.v_for`, :meth:`LocalLaw.bumpless`).  Every method takes the
secondary state as the keyword ``delta`` [V] (default 0); :meth:`LocalLaw.step` returns
(u, v_next, delta_next).
"""

from __future__ import annotations

import math

import msgspec

_S = dict(frozen=True, array_like=True, forbid_unknown_fields=True)


class LawError(ValueError):
    """A local law that cannot be built or inverted (names the field and value)."""


class Peer(msgspec.Struct, **_S):
    """A link j -> i with its gain: k_ij [V per A/kW] in ``peers`` (consensus), kappa_ij
    [V/s per A/kW] in ``sec`` (secondary)."""

    j: int
    k: float


class Lead(msgspec.Struct, **_S):
    """Reference lead of a re-design (docs/theory.md "Reference lead"): from `tick` on the
    references are V_r + f lead.V, I_t_ref + f lead.I, u_s + f lead.u with
    f = exp(-(k - tick) h / tau)."""

    tick: int  # the activation tick of the law that carries it
    tau: float  # [s] > 0
    V: float  # [V]
    I: float  # [A]
    u: float  # [V]


class Transfer(msgspec.Struct, **_S):
    """Bumpless transfer: a feed-forward d [V] added to u that ramps linearly to 0 over
    `ticks` ticks from `tick` on (d (ticks - (k - tick)) / ticks)."""

    tick: int
    ticks: int
    d: float  # [V]


class SetPoint(msgspec.Struct, **_S):
    """What the network part of DG i's law hands to its converter for one secondary period
    (LocalLaw.setpoint; the converter execution): the firmware runs, on its own readings at
    the primary rate h_p (dcmg_model/firmware.py)::

        u = a + k_V V + k_I I_t + k_v v          v <- v + h_p (V - r)   (frozen unless active)

    and adds `dv` to v once per correction id `reset` (> 0; the bumpless start or switch of
    a law): every set-point after a correction repeats it with the same id, so that a lost
    or superseded set-point cannot lose it, and the converter applies it once.  Units: a, r
    [V]; k_V [V/V], k_I [V/A] (the DG's own share of the consensus included), k_v [V/(V s)],
    dv [V s]."""

    a: float
    r: float
    k_V: float
    k_I: float
    k_v: float
    active: bool = True
    dv: float = 0.0
    reset: int = 0  # the id of the correction dv (0: none)

    def check(self, dg: int = -1) -> "SetPoint":
        for f in ("a", "r", "k_V", "k_I", "k_v", "dv"):
            x = getattr(self, f)
            if not math.isfinite(x):
                raise LawError(f"set-point of DG {dg}: {f} = {x!r} is not finite")
        return self


LEAD_OFF = 1e-6  # a lead whose factor f fell below this is over (LocalLaw.lead_factor)


class LocalLaw(msgspec.Struct, **_S):
    """The law of DG `dg` (see module doc).  Units: K0 = (k_V [V/V], k_I [V/A], k_v
    [V/(V s)]), V_r, u_s [V], I_t_ref [A], P_n [kW], h [s], shares [A/kW]; peers k_ij
    [V per A/kW], sec kappa_ij [V/s per A/kW] (>= 0), delta [V]."""

    dg: int
    K0: tuple[float, float, float]
    V_r: float
    u_s: float
    I_t_ref: float
    P_n: float
    h: float
    peers: tuple[Peer, ...] = ()
    lead: Lead | None = None
    transfer: Transfer | None = None
    active: bool = True
    sec: tuple[Peer, ...] = ()  # secondary links j -> i, kappa_ij (Eq:secondary)
    sec_tp: float = 0.0  # [s] T_p: the integrator's reference is V_r + delta + T_p d delta/dt (Eq:secondary_pi)
    # [V] the stepped secondary state is kept within +/- delta_max (None: no limit, the default of
    # a design: a clamp acting at one end of a link breaks the conserved sum of delta, so it is a
    # hard limit for a user who wants one, not part of the certified law)
    delta_max: float | None = None

    # ------------------------------------------------------------ checks
    def check(self, N: int | None = None) -> "LocalLaw":
        """Raise LawError naming the first field that is not a valid law; returns self."""
        for f in ("V_r", "u_s", "I_t_ref", "P_n", "h"):
            x = getattr(self, f)
            if not math.isfinite(x):
                raise LawError(f"law of DG {self.dg}: {f} = {x!r} is not finite")
        if not self.P_n > 0:
            raise LawError(f"law of DG {self.dg}: P_n = {self.P_n!r} kW must be positive")
        if not self.h > 0:
            raise LawError(f"law of DG {self.dg}: h = {self.h!r} s must be positive")
        if len(self.K0) != 3 or not all(math.isfinite(x) for x in self.K0):
            raise LawError(f"law of DG {self.dg}: K0 = {list(self.K0)!r}: expected 3 finite gains")
        seen = set()
        for p in self.peers:
            if p.j == self.dg or p.j in seen or p.j < 0 or (N is not None and p.j >= N) or not math.isfinite(p.k):
                raise LawError(f"law of DG {self.dg}: peer j = {p.j}, k = {p.k!r} is not a valid link"
                               + (f" of a {N}-DG grid" if N is not None else ""))
            seen.add(p.j)
        seen = set()
        for p in self.sec:
            if (p.j == self.dg or p.j in seen or p.j < 0 or (N is not None and p.j >= N)
                    or not (math.isfinite(p.k) and p.k >= 0.0)):
                raise LawError(f"law of DG {self.dg}: secondary peer j = {p.j}, kappa = {p.k!r} is not a valid "
                               "link (kappa >= 0, finite)" + (f" of a {N}-DG grid" if N is not None else ""))
            seen.add(p.j)
        if not (math.isfinite(self.sec_tp) and self.sec_tp >= 0.0):
            raise LawError(f"law of DG {self.dg}: sec_tp = {self.sec_tp!r} s must be finite and >= 0")
        if self.delta_max is not None and not (math.isfinite(self.delta_max) and self.delta_max > 0.0):
            raise LawError(f"law of DG {self.dg}: delta_max = {self.delta_max!r} V must be positive")
        ld = self.lead
        if ld is not None:
            if not (ld.tau > 0 and math.isfinite(ld.tau)):
                raise LawError(f"law of DG {self.dg}: lead.tau = {ld.tau!r} s must be positive")
            for f in ("V", "I", "u"):
                if not math.isfinite(getattr(ld, f)):
                    raise LawError(f"law of DG {self.dg}: lead.{f} = {getattr(ld, f)!r} is not finite")
        tr = self.transfer
        if tr is not None and (tr.ticks < 1 or not math.isfinite(tr.d)):
            raise LawError(f"law of DG {self.dg}: transfer ticks = {tr.ticks}, d = {tr.d!r} invalid")
        return self

    # ------------------------------------------------------------ the law
    def lead_factor(self, tick: int) -> float:
        """f(tick) of the lead (0 before its tick, without a lead, or once below LEAD_OFF)."""
        ld = self.lead
        if ld is None or tick < ld.tick:
            return 0.0
        f = math.exp(-(tick - ld.tick) * self.h / ld.tau)
        return f if f >= LEAD_OFF else 0.0

    def transfer_term(self, tick: int) -> float:
        tr = self.transfer
        if tr is None or tick < tr.tick or tick >= tr.tick + tr.ticks:
            return 0.0
        return tr.d * (tr.ticks - (tick - tr.tick)) / tr.ticks

    def secondary(self, I_t: float, shares, skip=()) -> float:
        """d delta_i/dt = -sum_j kappa_ij (s_i - s_j) [V/s] over the secondary peers not in
        `skip` (Eq:secondary); 0 out of service (delta frozen)."""
        if not self.active:
            return 0.0
        s_i = I_t / self.P_n
        d = 0.0
        for p in self.sec:
            if p.j not in skip:
                d -= p.k * (s_i - shares[p.j])
        return d

    def u(self, V: float, I_t: float, v: float, shares=(), skip=(), tick: int = 0, delta: float = 0.0) -> float:
        """u_i [V] (Eq:Controller + Eq:ControllerG + lead + transfer); shares[j] = s_j;
        delta [V] the secondary state (the reference V_r + delta).  :meth:`parts`."""
        a, kI_eff, _, _ = self.parts(I_t, shares, skip, tick, delta)
        return a + self.K0[0] * V + kI_eff * I_t + self.K0[2] * v

    def dv(self, V: float, tick: int = 0, delta: float = 0.0, I_t: float = 0.0, shares=(), skip=()) -> float:
        """dv_i/dt = V_i - V_r,i - delta_i - T_p d delta_i/dt (- f lead.V) [V] (Eq:error,
        Eq:secondary_pi; I_t and the shares are read only when T_p > 0); 0 out of service."""
        if not self.active:
            return 0.0
        ref = self.V_r + delta
        if self.sec_tp and self.sec:
            ref += self.sec_tp * self.secondary(I_t, shares, skip)
        if self.lead is not None:
            ref += self.lead_factor(tick) * self.lead.V
        return V - ref

    def parts(self, I_t: float, shares=(), skip=(), tick: int = 0,
              delta: float = 0.0) -> tuple[float, float, float, float]:
        """(a, k_I', r, delta_next): the law of tick k as an affine map of the DG's own
        signals, the one arithmetic of :meth:`step` and :meth:`setpoint`::

            u_i(k)   = a + k_V V_i + k_I' I_ti + k_v v_i
            v_i(k+1) = v_i(k) + h (V_i - r)             (v frozen out of service)

        a [V] collects u_s, the references (V_r + delta, I_t_ref), the peers' part of the
        consensus -sum_j k_ij s_j, the lead and the transfer; k_I' = k_I + sum_j k_ij / P_n
        [V/A] (the DG's own share in the consensus, Eq:ControllerG); r [V] the integrator's
        reference V_r + delta + T_p d delta/dt + f lead.V (Eq:error, Eq:secondary_pi);
        delta_next = delta + h d delta/dt (Eq:secondary, kept within delta_max).  `I_t` is
        read by the secondary layer only (its own share s_i in d delta/dt)."""
        kV, kI, kv = self.K0
        ref = self.V_r + delta
        a = self.u_s - kV * ref - kI * self.I_t_ref
        kI_eff = kI
        if self.active:
            g = 0.0
            w = 0.0
            for p in self.peers:
                j = p.j
                if j not in skip:
                    g += p.k
                    w += p.k * shares[j]
            a -= w
            kI_eff = kI + g / self.P_n
            if self.sec:
                s_i = I_t / self.P_n
                d = 0.0
                for p in self.sec:
                    j = p.j
                    if j not in skip:
                        d -= p.k * (s_i - shares[j])
                nxt = delta + self.h * d
                dm = self.delta_max
                if dm is not None and not -dm <= nxt <= dm:  # anti-windup: delta stays in +-delta_max
                    nxt = dm if nxt > dm else -dm
                    d = (nxt - delta) / self.h
                if self.sec_tp:
                    ref += self.sec_tp * d  # the integrator's reference (Eq:secondary_pi)
                delta = nxt
        ld = self.lead
        if ld is not None:
            f = self.lead_factor(tick)
            if f:
                a += f * (ld.u - kV * ld.V - kI * ld.I)
                ref += f * ld.V
        if self.transfer is not None:
            a += self.transfer_term(tick)
        return a, kI_eff, ref, delta

    def step(self, V: float, I_t: float, v: float, shares=(), skip=(), tick: int = 0,
             delta: float = 0.0) -> tuple[float, float, float]:
        """(u_i(k), v_i(k+1), delta_i(k+1)): the command of tick k and the law's state after
        it (the networked execution: the whole law per tick; :meth:`parts`)."""
        a, kI_eff, ref, delta = self.parts(I_t, shares, skip, tick, delta)
        kV, _, kv = self.K0
        u = a + kV * V + kI_eff * I_t + kv * v
        return u, (v + self.h * (V - ref) if self.active else v), delta

    def setpoint(self, I_t: float, shares=(), skip=(), tick: int = 0, delta: float = 0.0,
                 dv: float = 0.0, reset: int = 0) -> tuple["SetPoint", float]:
        """(SetPoint, delta_next): the network part of tick k for the converter's firmware
        (the converter execution, docs/theory.md "Two executions"): held by the converter
        over the secondary period, which runs u = a + K [V, I_t, v] on its own readings at
        the primary rate.  dv [V s], reset: the firmware's integrator correction and its id
        (the bumpless switch of a new law)."""
        a, kI_eff, ref, delta = self.parts(I_t, shares, skip, tick, delta)
        kV, _, kv = self.K0
        return SetPoint(a, ref, kV, kI_eff, kv, self.active, dv, reset), delta

    # ------------------------------------------------------------ inverse, transfer
    def v_for(self, u_target: float, V: float, I_t: float, shares=(), skip=(), tick: int = 0,
              delta: float = 0.0) -> float:
        """The integrator state v_i for which u(..., delta) = u_target (u is affine in v with
        slope k_v).  Raises LawError when k_v = 0 or the result is not finite."""
        kv = self.K0[2]
        if kv == 0.0:
            raise LawError(f"law of DG {self.dg}: k_v = 0, the integrator cannot match a command")
        v = (u_target - self.u(V, I_t, 0.0, shares, skip, tick, delta)) / kv
        if not math.isfinite(v):
            raise LawError(f"law of DG {self.dg}: no finite v for u = {u_target!r} V")
        return v

    def bumpless(self, u_old: float, V: float, I_t: float, v: float, shares=(), skip=(), tick: int = 0,
                 ticks: int = 50, how: str = "feedforward", delta: float = 0.0) -> tuple["LocalLaw", float]:
        """Switch to this law at `tick` without a step of u (docs/drills.md, "Switch of law"):
        'feedforward' resets v to 0 and adds d = u_old - u(v = 0) as a Transfer ramping to 0
        over `ticks` ticks; 'integrator' (or ticks = 0) keeps no transfer and returns the v
        for which u = u_old.  `delta` is the secondary state the new law starts with (kept
        across the switch by the controller: u_new is evaluated with it).  Returns (law, v);
        unchanged (self, v) when k_v = 0 or u_old is not finite."""
        if how not in ("feedforward", "integrator"):
            raise LawError(f"transfer = {how!r}: expected 'feedforward' or 'integrator'")
        base = msgspec.structs.replace(self, transfer=None) if self.transfer is not None else self
        if self.K0[2] == 0.0 or not math.isfinite(u_old):
            return base, v
        if how == "feedforward" and ticks > 0:
            d = u_old - base.u(V, I_t, 0.0, shares, skip, tick, delta)
            if not math.isfinite(d):
                return base, v
            return msgspec.structs.replace(base, transfer=Transfer(int(tick), int(ticks), float(d))), 0.0
        return base, base.v_for(u_old, V, I_t, shares, skip, tick, delta)

    # ------------------------------------------------------------ end of the transients
    def transient_end(self) -> int | None:
        """The first tick at which the lead or the transfer may be over (then :meth:`settle`
        drops it; it may take a tick more: f is checked, not assumed); None when the law
        carries neither."""
        ends = []
        if self.lead is not None:
            ld = self.lead
            ends.append(ld.tick + int(math.log(1.0 / LEAD_OFF) * ld.tau / self.h))
        if self.transfer is not None:
            ends.append(self.transfer.tick + self.transfer.ticks)
        return min(ends) if ends else None

    def settle(self, tick: int) -> "LocalLaw":
        """The law without the lead / transfer that are over at `tick` (f below LEAD_OFF,
        the ramp ended; neither comes back later): the same u and dv from `tick` on, at the
        cost of the plain law.  Self when nothing is over."""
        ld, tr = self.lead, self.transfer
        drop = {}
        if ld is not None and tick >= ld.tick and self.lead_factor(tick) == 0.0:
            drop["lead"] = None
        if tr is not None and tick >= tr.tick + tr.ticks:
            drop["transfer"] = None
        return msgspec.structs.replace(self, **drop) if drop else self

    # ------------------------------------------------------------ variants
    def without_sec(self, js) -> "LocalLaw":
        """The law with the secondary links to the DGs in `js` removed (the consensus kept): a
        DG that has just (re)joined stays out of the secondary sums until its current is up
        (services/controller_law.py, JOIN_HOLD_S); with its own index in `js` the DG's own
        secondary state is frozen (no secondary link at all)."""
        js = set(js)
        if self.dg in js:
            return msgspec.structs.replace(self, sec=()) if self.sec else self
        if not any(p.j in js for p in self.sec):
            return self
        return msgspec.structs.replace(self, sec=tuple(p for p in self.sec if p.j not in js))

    def without(self, js) -> "LocalLaw":
        """The law with the links to the DGs in `js` removed, consensus and secondary
        (tripped or absent peers)."""
        js = set(js)
        if not any(p.j in js for p in self.peers) and not any(p.j in js for p in self.sec):
            return self
        return msgspec.structs.replace(self, peers=tuple(p for p in self.peers if p.j not in js),
                                       sec=tuple(p for p in self.sec if p.j not in js))

    def in_service(self, active: bool) -> "LocalLaw":
        return self if bool(active) == self.active else msgspec.structs.replace(self, active=bool(active))

    def with_lead(self, lead: Lead | None) -> "LocalLaw":
        return msgspec.structs.replace(self, lead=lead)

    def peer_js(self) -> list[int]:
        """The DGs whose shares this law reads: its consensus peers, then the secondary
        peers that are not also consensus peers (the subscriptions, the lockstep wait and
        the stale check of the controller)."""
        js = [p.j for p in self.peers]
        if self.sec:
            js += [p.j for p in self.sec if p.j not in js]
        return js


# ---------------------------------------------------------------- secondary gains of a design
def design_kappa(design):
    """The secondary gains kappa (N x N nested list, [V/s per A/kW]) of a design, or None
    when it has none: the ONE place the design's field is read (``design.secondary.kappa``,
    added by codesign, C2; a design without the field, or with secondary = None, has no
    secondary layer)."""
    sec = getattr(design, "secondary", None)
    kappa = getattr(sec, "kappa", None) if sec is not None else None
    if kappa is None:
        return None
    return [[float(x) for x in row] for row in kappa]


def design_tp(design) -> float:
    """T_p [s] of a design's secondary layer (0 without one, or in files made before it)."""
    sec = getattr(design, "secondary", None)
    return float(getattr(sec, "T_p", 0.0) or 0.0) if sec is not None else 0.0


def sec_peers(kappa, i: int, drop=()) -> tuple[Peer, ...]:
    """DG i's secondary links Peer(j, kappa_ij) from a kappa matrix (None: none), less the
    DGs in `drop`."""
    if kappa is None:
        return ()
    row = kappa[i]
    drop = set(int(j) for j in drop)
    return tuple(Peer(j, float(row[j])) for j in range(len(row)) if j != i and row[j] != 0.0 and j not in drop)
