"""The dashboard's state of the grid and the frames it sends: pure Python, no zenoh, no HTTP.

`GridView` is fed with *decoded* messages (services.protocol: Telemetry, Status, Config,
ConfigAck, Permit, faults.FaultSet) and liveliness changes; each `on_*` method checks the
content (a telemetry sample of the wrong length, a config for DG 9 of 4, ...) and raises
ValueError on impossible content, which the caller counts as rejected.  It holds no lock
of its own: the server (services/dashboard/server.py) calls every method under one lock.

What it keeps (the control side's view, docs/protocol.md "The observation boundary"):
the telemetry readings (a bounded ring of points for the plot), the status contacts
(line breakers, DG breakers, leaving, held recloses, de-energised PCCs), the configs per
DG (epoch, activation tick, links, V_r), the acknowledgements, the statuses (stale peers,
the manager's text), the fault set in force, the permits, and the liveliness tokens.
Never the ground truth (`truth`) and never the `events` key (load events are the
observation boundary's other side; line and DG events show as status contacts).
"""

from __future__ import annotations

import collections
import math
import re
import time

BAND = 0.05  # the voltage band drawn around V_ref: +-5 % (the drills' criterion, docs/drills.md)
MAX_POINTS = 6000  # telemetry points kept for a client that (re)connects
MAX_LOG = 400  # log entries kept
MAX_REDESIGNS = 100
_LOST_RE = re.compile(r"\((\d+),\s*(\d+)\)")


def num(x, nd: int = 4):
    """A float for JSON: rounded to `nd` decimals, None where not finite (JSON has no NaN)."""
    try:
        x = float(x)
    except (TypeError, ValueError):
        return None
    return round(x, nd) if math.isfinite(x) else None


def grid_doc(grid, band: float = BAND) -> dict:
    """/api/grid: the grid's structure (names, ratings, the physical graph), V_ref and the
    band; no load parameter."""
    dgs = [{"name": d.name, "P_n": d.P_n, "x": d.position.x, "y": d.position.y} for d in grid.dgs]
    if all(d["x"] == 0 and d["y"] == 0 for d in dgs) and len(dgs) > 1:  # no positions: a circle
        n = len(dgs)
        for i, d in enumerate(dgs):
            d["x"] = 0.5 + 0.42 * math.cos(2 * math.pi * i / n - math.pi / 2)
            d["y"] = 0.5 + 0.42 * math.sin(2 * math.pi * i / n - math.pi / 2)
    lines = [{"name": ln.name, "from": int(a), "to": int(b), "R": ln.R, "L": ln.L, "meter": ln.meter}
             for ln, (a, b) in zip(grid.lines, grid.endpoints())]
    return {"name": grid.name, "V_ref": grid.V_ref, "band": band,
            "V_lo": grid.V_ref * (1 - band), "V_hi": grid.V_ref * (1 + band),
            "V_min": grid.V_min, "V_max": grid.V_max, "dgs": dgs, "lines": lines}


def fault_text(f, names) -> str:
    """One fault of a FaultSet in words: 'drop DG2 -> DG3 from tick 500 until 1500'."""
    def dg(i):
        return "every DG" if i < 0 else (names[i] if 0 <= i < len(names) else f"DG#{i}")

    if f.kind == "isolate":
        what = f"isolate {dg(f.dst)}"
    else:
        what = f"{f.kind} {dg(f.src)} -> {dg(f.dst)}"
        if f.kind == "loss":
            what += f" p={f.p:g}"
        elif f.kind == "delay":
            what += f" {f.delay_ticks}+{f.jitter_ticks} ticks"
    win = f" from tick {f.from_tick}" + (f" until {f.until_tick}" if f.until_tick >= 0 else "")
    return what + win


class GridView:
    """The live state of one grid as the control side sees it (see the module docstring)."""

    def __init__(self, grid, clock=time.time):
        self.grid = grid
        self.N, self.L = grid.N, grid.L
        self.names = [d.name for d in grid.dgs]
        self.P_n = [float(d.P_n) for d in grid.dgs]
        self.ends = [tuple(map(int, e)) for e in grid.endpoints()]
        self.clock = clock
        self.points: collections.deque = collections.deque(maxlen=MAX_POINTS)  # (seq, t, V[], s[])
        self.pt_seq = 0  # telemetry samples taken (the seq of the newest point)
        self.log: collections.deque = collections.deque(maxlen=MAX_LOG)  # (seq, wall, t, kind, text)
        self.log_seq = 0
        self.tel = None  # the newest Telemetry (not final)
        self.final = False  # the plant sent its closing sample
        self.status: dict[str, object] = {}  # "plant", "manager", "controller/0", ...
        self.configs: dict[int, dict[int, object]] = {i: {} for i in range(self.N)}  # dg -> epoch -> Config
        self.epochs: dict[int, dict] = {}  # epoch -> re-design log entry
        self.acks: dict[int, dict[int, bool]] = {}  # epoch -> dg -> active
        self.alive: set[str] = set()  # liveliness tokens: "plant", "controller/0", ...
        self.alive_seen = False  # a liveliness answer came (else 'absent' means 'unknown')
        self.faults: list[str] = []  # the fault set in force, in words
        self.fault_rev = None
        self.counters: collections.Counter = collections.Counter()
        self.manager_lost: set[tuple[int, int]] = set()  # (listener, sender) from the manager's status

    # ------------------------------------------------------------ inputs
    def note(self, kind: str, text: str) -> None:
        """A line of the page's log (kind: line, dg, epoch, fault, link, manager, alive, run)."""
        self.log_seq += 1
        t = self.tel.t if self.tel is not None else None
        self.log.append((self.log_seq, self.clock(), t, kind, text))

    def on_telemetry(self, m) -> None:
        N, L = self.N, self.L
        if len(m.V) != N or len(m.I_t) != N or len(m.tripped) != N or len(m.closed) != L:
            raise ValueError(f"telemetry of tick {m.tick}: {len(m.V)} voltages, {len(m.closed)} lines "
                             f"for a grid of {N} DGs, {L} lines")
        self.counters["telemetry"] += 1
        if m.final:
            self.final = True
            self.note("run", f"plant: closing sample at tick {m.tick}")
            return
        prev = self.tel
        if prev is not None and m.tick < prev.tick:  # a new run (or a restarted plant)
            self.note("run", f"telemetry tick went back from {prev.tick} to {m.tick}: a new run")
            prev = None
            self.final = False
        self.tel = m
        self.pt_seq += 1
        self.points.append((self.pt_seq, float(m.t), [num(v, 4) for v in m.V],
                            [num(i / p, 4) if p else None for i, p in zip(m.I_t, self.P_n)]))
        if prev is not None:
            self._contacts(prev, m)

    @staticmethod
    def _flag(lst, k) -> bool:
        return bool(lst[k]) if k < len(lst) else False

    def _contacts(self, a, b) -> None:
        """Log the status contacts that changed between telemetry samples a and b."""
        f = self._flag
        for k in range(self.L):
            i, j = self.ends[k]
            where = f"{self.grid.lines[k].name} ({self.names[i]}-{self.names[j]})"
            if f(a.closed, k) != f(b.closed, k):
                self.note("line", f"{where} {'closed' if f(b.closed, k) else 'opened'}")
            if f(b.reclose, k) and not f(a.reclose, k):
                self.note("line", f"{where} close held by the synchronism interlock")
        for i in range(self.N):
            n = self.names[i]
            if f(a.tripped, i) != f(b.tripped, i):
                self.note("dg", f"{n} breaker {'tripped' if f(b.tripped, i) else 'reclosed'}")
            if f(b.leaving, i) and not f(a.leaving, i):
                self.note("dg", f"{n} announced leaving")
            if f(a.dead, i) != f(b.dead, i):
                self.note("dg", f"{n} PCC {'de-energised' if f(b.dead, i) else 'energised again'}")

    def on_status(self, m) -> None:
        key = m.role if m.dg < 0 else f"{m.role}/{m.dg}"
        if m.role == "controller" and not 0 <= m.dg < self.N:
            raise ValueError(f"status of controller {m.dg} of {self.N}")
        old = self.status.get(key)
        self.status[key] = m
        if m.role == "controller" and set(m.stale_peers) != set(old.stale_peers if old else ()):
            now = sorted(set(m.stale_peers))
            self.note("link", f"{self.names[m.dg]} stale peers: "
                              + (", ".join(self.names[j] if 0 <= j < self.N else str(j) for j in now) or "none"))
        if m.role == "manager":
            if "lost links" in m.text:
                self.manager_lost = {(int(a), int(b)) for a, b in _LOST_RE.findall(m.text.split("lost links", 1)[1])}
            if old is None or old.text != m.text:
                self.note("manager", f"manager: {m.text}")

    def on_config(self, m, key_dg: int | None = None, fresh: bool = True) -> None:
        """A Config (published: `fresh`; a reply of the manager's queryable, which may come
        after a newer epoch was published: not fresh, then it only fills a gap)."""
        if not 0 <= m.dg < self.N:
            raise ValueError(f"config for DG {m.dg} of {self.N}")
        if key_dg is not None and key_dg != m.dg:
            raise ValueError(f"config for DG {m.dg} on the key of DG {key_dg}")
        m.check(self.N)  # protocol.ProtocolError (a ValueError) naming a bad field
        per = self.configs[m.dg]
        if per.get(m.epoch) == m or (not fresh and (m.epoch in per or (per and m.epoch < max(per)))):
            return  # a repeat (the queryable's answer, a re-send), or an answer older than what came
        if m.epoch in per or (per and m.epoch < max(per)):
            # an epoch seen before with other content, or an older one: a new run (its manager
            # counts from 1 again); what this DG had from that epoch on is of the old run
            for e in [e for e in per if e >= m.epoch]:
                del per[e]
        per[m.epoch] = m
        for e in sorted(per)[:-4]:  # keep the last few epochs per DG
            del per[e]
        e = self.epochs.get(m.epoch)
        if e is not None and (e["activation_tick"], e["reason"], e["design_id"]) != (
                m.activation_tick, m.reason, m.design_id):
            for old in [x for x in self.epochs if x >= m.epoch]:  # the old run's re-design log
                del self.epochs[old]
                self.acks.pop(old, None)
            e = None
        if e is None:
            e = self.epochs[m.epoch] = {"epoch": m.epoch, "reason": m.reason, "activation_tick": m.activation_tick,
                                        "design_id": m.design_id, "dgs": [], "wall": self.clock()}
            self.note("epoch", f"epoch {m.epoch}: {m.reason or '(no reason given)'}; "
                               f"activation at tick {m.activation_tick}")
            for old in sorted(self.epochs)[:-MAX_REDESIGNS]:
                del self.epochs[old]
        if m.dg not in e["dgs"]:
            e["dgs"].append(m.dg)

    def on_ack(self, m) -> None:
        if not 0 <= m.dg < self.N:
            raise ValueError(f"ack of DG {m.dg} of {self.N}")
        a = self.acks.setdefault(m.epoch, {})
        a[m.dg] = a.get(m.dg, False) or bool(m.active)
        for old in sorted(self.acks)[:-MAX_REDESIGNS]:
            del self.acks[old]

    def on_faults(self, m) -> None:
        texts = [fault_text(f, self.names) for f in m.faults]
        if m.revision == self.fault_rev and texts == self.faults:
            return  # a re-send
        self.fault_rev = m.revision
        self.faults = texts
        src = f" ({m.source})" if m.source else ""
        self.note("fault", f"faults rev {m.revision}{src}: " + ("; ".join(texts) if texts else "cleared"))

    def on_permit(self, m) -> None:
        if not 0 <= m.line < self.L:
            raise ValueError(f"permit for line {m.line} of {self.L}")
        dv = "" if not math.isfinite(m.dV) else f", |dV| = {m.dV:.3f} V"
        self.note("line", f"permit {self.grid.lines[m.line].name}: "
                          f"{'granted' if m.grant else 'refused'}{dv}" + (f" ({m.reason})" if m.reason else ""))

    def on_alive(self, token: str, put: bool) -> None:
        """A liveliness token `token` ("controller/2", "plant", ...) appeared (put) or went."""
        self.alive_seen = True
        if put and token not in self.alive:
            self.alive.add(token)
            self.note("alive", f"{token} alive")
        elif not put and token in self.alive:
            self.alive.discard(token)
            self.note("alive", f"{token} gone")

    def on_stop(self) -> None:
        self.note("run", "the launcher sent stop")

    # ------------------------------------------------------------ derived
    def in_force(self, dg: int):
        """The config of `dg` in force at the newest telemetry tick (the newest one if no
        telemetry yet), and the newest config still pending (activation tick ahead), or None."""
        per = self.configs[dg]
        if not per:
            return None, None
        tick = self.tel.tick if self.tel is not None else None
        cur = pend = None
        for e in sorted(per):
            c = per[e]
            if tick is None or c.activation_tick <= tick:
                cur = c
            else:
                pend = c
        if cur is None:  # every config still ahead (the first one before its tick)
            cur, pend = pend, None
        return cur, pend

    def dg_state(self, i: int) -> str:
        """running | tripped | leaving | absent (no liveliness token of its controller) | unknown."""
        tel = self.tel
        if tel is not None and self._flag(tel.tripped, i):
            return "tripped"
        if tel is not None and self._flag(tel.leaving, i):
            return "leaving"
        if f"controller/{i}" not in self.alive:
            return "absent" if self.alive_seen else "unknown"
        return "running"

    def links(self) -> list[dict]:
        """The communication graph: one entry per unordered pair {a, b} linked in the configs
        in force (consensus peers or secondary links, either direction) or lost by the
        manager's account; state: active | stale (a listener reports the other stale) |
        lost (the manager counts it lost, or an end's controller has no liveliness)."""
        dirs: dict[tuple[int, int], set] = {}
        for i in range(self.N):
            c, _ = self.in_force(i)
            if c is None:
                continue
            for j in {p.j for p in c.law.peers} | {p.j for p in c.law.sec}:
                if 0 <= j < self.N and j != i:
                    dirs.setdefault((min(i, j), max(i, j)), set()).add((i, j))  # i listens to j
        lost_pairs = {(min(a, b), max(a, b)) for a, b in self.manager_lost}
        out = []
        for pair in sorted(set(dirs) | lost_pairs):
            a, b = pair
            stale = any(j in self._stale(i) for i, j in ((a, b), (b, a)))
            absent = any(self.dg_state(x) == "absent" for x in pair)
            if pair in lost_pairs or absent:
                state = "lost"
            elif stale:
                state = "stale"
            else:
                state = "active"
            listen = sorted(dirs.get(pair, ()))
            out.append({"a": a, "b": b, "state": state, "in_force": pair in dirs,
                        "dirs": [f"{self.names[i]}<-{self.names[j]}" for i, j in listen]})
        return out

    def _stale(self, i: int) -> set:
        s = self.status.get(f"controller/{i}")
        return set(s.stale_peers) if s is not None else set()

    def epoch_now(self) -> tuple[int, int | None]:
        """(the highest epoch in force at some DG, the highest epoch still pending or None)."""
        cur, pend = 0, None
        for i in range(self.N):
            c, p = self.in_force(i)
            if c is not None:
                cur = max(cur, c.epoch)
            if p is not None:
                pend = p.epoch if pend is None else max(pend, p.epoch)
        return cur, pend

    # ------------------------------------------------------------ frames
    def frame(self, since_pt: int = 0, since_log: int = 0, max_points: int = MAX_POINTS) -> dict:
        """The JSON-able frame of the page: the points with seq > since_pt (the newest
        `max_points` of them), the log entries with seq > since_log, and the whole small
        state (per DG, per line, links, epochs, faults, counters)."""
        tel = self.tel
        pts = [p for p in self.points if p[0] > since_pt][-max_points:] if self.points else []
        dgs = []
        for i in range(self.N):
            c, pend = self.in_force(i)
            st = self.status.get(f"controller/{i}")
            dgs.append({
                "name": self.names[i], "state": self.dg_state(i),
                "dead": bool(tel is not None and self._flag(tel.dead, i)),
                "V": num(tel.V[i]) if tel is not None else None,
                "I_t": num(tel.I_t[i]) if tel is not None else None,
                "s": num(tel.I_t[i] / self.P_n[i]) if tel is not None and self.P_n[i] else None,
                "epoch": c.epoch if c is not None else None,
                "pending": pend.epoch if pend is not None else None,
                "V_r": num(c.law.V_r) if c is not None else None,
                "peers": sorted({p.j for p in c.law.peers}) if c is not None else [],
                "sec": sorted({p.j for p in c.law.sec}) if c is not None else [],
                "stale": sorted(set(st.stale_peers)) if st is not None else [],
                "ctl_epoch": st.epoch if st is not None else None,
                "malformed": int(st.counters.get("malformed", 0)) if st is not None else 0,
            })
        lines = []
        for k in range(self.L):
            lines.append({"closed": bool(tel.closed[k]) if tel is not None else None,
                          "held": bool(tel is not None and self._flag(tel.reclose, k)),
                          "I_l": num(tel.I_l[k]) if tel is not None and k < len(tel.I_l) else None})
        cur, pend = self.epoch_now()
        red = []
        for e in sorted(self.epochs):
            d = self.epochs[e]
            acks = self.acks.get(e, {})
            red.append({"epoch": e, "reason": d["reason"], "activation_tick": d["activation_tick"],
                        "dgs": len(d["dgs"]), "acked": len(acks), "active": sum(1 for v in acks.values() if v),
                        "wall": d["wall"]})
        man = self.status.get("manager")
        plant = self.status.get("plant")
        return {
            "type": "frame", "wall": self.clock(),
            "tick": tel.tick if tel is not None else None, "t": num(tel.t, 4) if tel is not None else None,
            "final": self.final, "samples": self.pt_seq,
            "pts": {"seq": pts[-1][0] if pts else since_pt, "t": [p[1] for p in pts],
                    "V": [p[2] for p in pts], "s": [p[3] for p in pts]},
            "dgs": dgs, "lines": lines, "links": self.links(),
            "epoch": cur, "pending": pend, "redesigns": red,
            "manager": man.text if man is not None else None,
            "plant": plant.text if plant is not None else None,
            "alive": sorted(self.alive), "faults": list(self.faults),
            "log": [{"seq": s, "wall": w, "t": num(t, 3), "kind": k, "text": x}
                    for (s, w, t, k, x) in self.log if s > since_log],
            "log_seq": self.log_seq, "counters": dict(self.counters),
        }
