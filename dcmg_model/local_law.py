"""The local law of one DG: the one place where the per-DG controller is written.

Per DG i, from its own measurements V_i, I_ti, its integrator state v_i and the shares
s_j = I_tj/P_nj of the peers it listens to (Eq:Controller, Eq:ControllerG, Eq:error)::

    u_i     = u_s,i + k_V (V_i - V_r,i) + k_I (I_ti - I_t_ref,i) + k_v v_i
              + sum_j k_ij (s_i - s_j)                        s_i = I_ti / P_ni
              + f(k) (lead.u - k_V lead.V - k_I lead.I)       reference lead (theory §9)
              + transfer(k)                                   bumpless transfer (drills.md)
    v_i(k+1) = v_i(k) + h (V_i - V_r,i - f(k) lead.V)         forward Euler of Eq:error

with f(k) = exp(-(k - lead.tick) h / lead.tau) from the lead's tick on (0 before it,
and no lead at all when ``lead`` is None).  A peer in `skip` (a stale share, a gone
peer) has its term dropped, as if k_ij = 0 for that tick.  A DG out of service
(``active`` False) keeps its integrator frozen.

:class:`LocalLaw` is a frozen msgspec Struct: the same object is built from a design
(``codesign.artifact.Design.local_law``, ``HierarchicalLaw.local``), travels on the wire
inside the manager's Config, is stepped per tick by the controller (plain floats, no
numpy: ~2 us a tick) and by the offline ZOH simulation, and is inverted for bumpless
starts (:meth:`LocalLaw.v_for`, :meth:`LocalLaw.bumpless`).
"""

from __future__ import annotations

import math

import msgspec

_S = dict(frozen=True, array_like=True, forbid_unknown_fields=True)


class LawError(ValueError):
    """A local law that cannot be built or inverted (names the field and value)."""


class Peer(msgspec.Struct, **_S):
    """A consensus link j -> i with gain k_ij [V per A/kW]."""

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


LEAD_OFF = 1e-6  # a lead whose factor f fell below this is over (LocalLaw.lead_factor)


class LocalLaw(msgspec.Struct, **_S):
    """The law of DG `dg` (see module doc).  Units: K0 = (k_V [V/V], k_I [V/A], k_v
    [V/(V s)]), V_r, u_s [V], I_t_ref [A], P_n [kW], h [s], shares [A/kW]."""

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

    def consensus(self, I_t: float, shares, skip=()) -> float:
        """sum_j k_ij (s_i - s_j) over the peers not in `skip` (Eq:ControllerG)."""
        s_i = I_t / self.P_n
        u_g = 0.0
        for p in self.peers:
            if p.j not in skip:
                u_g += p.k * (s_i - shares[p.j])
        return u_g

    def u(self, V: float, I_t: float, v: float, shares=(), skip=(), tick: int = 0) -> float:
        """u_i [V] (Eq:Controller + Eq:ControllerG + lead + transfer); shares[j] = s_j."""
        kV, kI, kv = self.K0
        u = self.u_s + kV * (V - self.V_r) + kI * (I_t - self.I_t_ref) + kv * v
        if self.active:  # a DG out of service leaves the consensus
            u += self.consensus(I_t, shares, skip)
        if self.lead is not None:
            f = self.lead_factor(tick)
            if f:
                ld = self.lead
                u += f * (ld.u - kV * ld.V - kI * ld.I)
        if self.transfer is not None:
            u += self.transfer_term(tick)
        return u

    def dv(self, V: float, tick: int = 0) -> float:
        """dv_i/dt = V_i - V_r,i (- f lead.V) [V] (Eq:error); 0 out of service."""
        if not self.active:
            return 0.0
        ref = self.V_r
        if self.lead is not None:
            ref += self.lead_factor(tick) * self.lead.V
        return V - ref

    def step(self, V: float, I_t: float, v: float, shares=(), skip=(), tick: int = 0) -> tuple[float, float]:
        """(u_i(k), v_i(k+1)): the command of tick k and the integrator after it.  The
        per-tick path of the controller: u and dv written out in one (the same arithmetic,
        f computed once; ~0.9 us for 6 peers)."""
        kV, kI, kv = self.K0
        u = self.u_s + kV * (V - self.V_r) + kI * (I_t - self.I_t_ref) + kv * v
        active = self.active
        if active:
            s_i = I_t / self.P_n
            u_g = 0.0
            for p in self.peers:
                j = p.j
                if j not in skip:
                    u_g += p.k * (s_i - shares[j])
            u += u_g
        ref = self.V_r
        ld = self.lead
        if ld is not None:
            f = self.lead_factor(tick)
            if f:
                u += f * (ld.u - kV * ld.V - kI * ld.I)
                ref += f * ld.V
        if self.transfer is not None:
            u += self.transfer_term(tick)
        return u, (v + self.h * (V - ref) if active else v)

    # ------------------------------------------------------------ inverse, transfer
    def v_for(self, u_target: float, V: float, I_t: float, shares=(), skip=(), tick: int = 0) -> float:
        """The integrator state v_i for which u(...) = u_target (u is affine in v with slope
        k_v).  Raises LawError when k_v = 0 or the result is not finite."""
        kv = self.K0[2]
        if kv == 0.0:
            raise LawError(f"law of DG {self.dg}: k_v = 0, the integrator cannot match a command")
        v = (u_target - self.u(V, I_t, 0.0, shares, skip, tick)) / kv
        if not math.isfinite(v):
            raise LawError(f"law of DG {self.dg}: no finite v for u = {u_target!r} V")
        return v

    def bumpless(self, u_old: float, V: float, I_t: float, v: float, shares=(), skip=(), tick: int = 0,
                 ticks: int = 50, how: str = "feedforward") -> tuple["LocalLaw", float]:
        """Switch to this law at `tick` without a step of u (docs/drills.md, "Switch of law"):
        'feedforward' resets v to 0 and adds d = u_old - u(v = 0) as a Transfer ramping to 0
        over `ticks` ticks; 'integrator' (or ticks = 0) keeps no transfer and returns the v
        for which u = u_old.  Returns (law, v); unchanged (self, v) when k_v = 0 or u_old is
        not finite."""
        if how not in ("feedforward", "integrator"):
            raise LawError(f"transfer = {how!r}: expected 'feedforward' or 'integrator'")
        base = msgspec.structs.replace(self, transfer=None) if self.transfer is not None else self
        if self.K0[2] == 0.0 or not math.isfinite(u_old):
            return base, v
        if how == "feedforward" and ticks > 0:
            d = u_old - base.u(V, I_t, 0.0, shares, skip, tick)
            if not math.isfinite(d):
                return base, v
            return msgspec.structs.replace(base, transfer=Transfer(int(tick), int(ticks), float(d))), 0.0
        return base, base.v_for(u_old, V, I_t, shares, skip, tick)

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
    def without(self, js) -> "LocalLaw":
        """The law with the links to the DGs in `js` removed (tripped or absent peers)."""
        js = set(js)
        if not any(p.j in js for p in self.peers):
            return self
        return msgspec.structs.replace(self, peers=tuple(p for p in self.peers if p.j not in js))

    def in_service(self, active: bool) -> "LocalLaw":
        return self if bool(active) == self.active else msgspec.structs.replace(self, active=bool(active))

    def with_lead(self, lead: Lead | None) -> "LocalLaw":
        return msgspec.structs.replace(self, lead=lead)

    def peer_js(self) -> list[int]:
        return [p.j for p in self.peers]
