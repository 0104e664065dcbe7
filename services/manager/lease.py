"""Which manager is active: the lease of a standby pair (issue 17 item 2), without Zenoh.

Every manager has an id (`dcmg manager --manager-id M`, `dcmg up --managers 2` starts ids 0
and 1) and a liveliness token (`alive/manager` for id 0, `alive/manager/<M>` for the others).
The rules, applied by :meth:`Lease.decide` on what the manager has seen:

* **the lowest live id holds the lease**: a manager is active when no manager of a lower id
  is alive; alive is its liveliness token, or an active lease message of it not after its token
  went (a manager publishes its lease before its token is up: a standby that saw only the lease
  must not take it);
* a manager that (re)starts while another manager is alive first *follows* for `grace_s`
  (default 1 s): it listens for the active manager's :class:`services.protocol.ManagerLease`
  (its term, epoch and state) and adopts that state, so that it takes over where the other
  left off; manager 0 alone takes the lease at once; a standby (id > 0) only after it has
  followed an active manager (or after `alone_s` without one), so that a standby started
  next to a manager still starting up does not take the lease first;
* taking the lease starts a **new term**, greater than every term seen and unique to the
  manager: ``(max_seen // TERM_SLOTS + 1) * TERM_SLOTS + id``; the configs it publishes carry
  it (Config.term) and the controllers take configs of the newest term only, ordered by
  (term, epoch) (services/security.py ConfigGuard): a manager that lost the lease cannot
  switch a controller back to its configs;
* **split brain** (two managers active, e.g. a partition between them healed): the higher
  id sees the lower one alive and steps down (`yield`); the lower one, seeing an active lease
  of a newer term than its own, takes a new term above it (`renew`).  Both happen at the
  first lease message after the heal (leases go out once a second): one active manager within
  about a second.

The manager service (services/manager/service.py) feeds it liveliness changes and lease
messages and acts on the decisions: ``take`` (become active: adopt, new term, a re-design as
the next epoch), ``yield`` (become a follower), ``renew`` (stay active with a new term: the next
epoch carries it).
"""

from __future__ import annotations

import msgspec

TERM_SLOTS = 16  # term % TERM_SLOTS is the manager id: terms are unique per manager


class Seen(msgspec.Struct):
    term: int
    epoch: int
    active: bool
    t: float  # monotonic [s] when it was received


class Lease:
    """The lease state of manager `mid` (module doc).  Not thread-safe: one thread (the
    manager's worker) calls it."""

    def __init__(self, mid: int, grace_s: float = 1.0, now: float = 0.0, alone_s: float = 60.0):
        if isinstance(mid, bool) or not isinstance(mid, int) or not 0 <= mid < TERM_SLOTS:
            raise ValueError(f"manager id = {mid!r}: expected an integer in 0..{TERM_SLOTS - 1}")
        if not grace_s >= 0:
            raise ValueError(f"grace_s = {grace_s!r}: expected >= 0")
        self.mid, self.grace_s, self.alone_s = mid, float(grace_s), float(alone_s)
        self.t0 = now
        self.followed = False  # an active manager's lease has been seen (its state adopted)
        self.live: set[int] = set()  # the other managers alive (liveliness, or an active lease)
        self.gone: set[int] = set()  # managers whose liveliness went (until it comes back)
        self.seen: dict[int, Seen] = {}  # the newest lease message of each other manager
        self.active = False
        self.term = 0  # this manager's term while active (0: never active)
        self.max_term = 0  # the newest term seen, own or others'
        self.max_epoch = 0  # the newest epoch seen in a lease

    def new_term(self) -> int:
        """A term newer than every term seen, unique to this manager (term % TERM_SLOTS = id);
        the first term of a grid is the id itself (manager 0 alone: term 0, as before terms)."""
        if self.max_term == 0 and not self.seen and self.term == 0:
            return self.mid
        return (self.max_term // TERM_SLOTS + 1) * TERM_SLOTS + self.mid

    # ------------------------------------------------------------ inputs
    def alive(self, mid: int, up: bool) -> None:
        if mid == self.mid:
            return
        (self.live.add if up else self.live.discard)(mid)
        (self.gone.discard if up else self.gone.add)(mid)
        if not up:
            self.seen.pop(mid, None)

    def lease(self, mid: int, term: int, epoch: int, active: bool, now: float) -> None:
        if mid == self.mid:
            return
        self.seen[mid] = Seen(int(term), int(epoch), bool(active), now)
        if active:
            self.followed = True
            if mid not in self.gone:
                # an active lease is a manager alive even before its liveliness token is seen
                # (a manager starting up publishes its lease first; the liveliness query of a
                # standby may also answer late): without this the standby took the lease too
                self.live.add(mid)
        self.max_term = max(self.max_term, int(term))
        self.max_epoch = max(self.max_epoch, int(epoch))

    # ------------------------------------------------------------ the rules
    def lowest(self) -> bool:
        return not any(m < self.mid for m in self.live)

    def newer_rival(self) -> Seen | None:
        """An active lease of another live manager with a newer term than this one's."""
        best = None
        for m, s in self.seen.items():
            if m in self.live and s.active and s.term > self.term and (best is None or s.term > best.term):
                best = s
        return best

    def decide(self, now: float) -> str | None:
        """'take', 'yield', 'renew' or None (module doc); updates active/term accordingly."""
        if not self.active:
            # manager 0 alone: at once; another manager alive: after grace_s, its state adopted
            # first.  A standby (id > 0) takes the lease only once it has followed an active
            # manager (or after alone_s with none: a standby started on its own)
            if self.mid > 0 and not self.followed and now - self.t0 < self.alone_s:
                return None
            if self.lowest() and (not self.live or now - self.t0 >= self.grace_s):
                self.term = self.new_term()
                self.max_term = max(self.max_term, self.term)
                self.active = True
                return "take"
            return None
        if not self.lowest():
            self.active = False
            return "yield"
        if self.newer_rival() is not None:
            self.term = self.new_term()
            self.max_term = self.term
            return "renew"
        return None
