"""Local stages solved in the DG processes (issue 14 item 3; docs/protocol.md "Local stages").

With `--local-stages dg` (dcmg up / dcmg manager / dcmg controller) each controller solves
its own DG's local stage at start - K0_i and the certificate of Th:Local_CPL it meets
(codesign.local_stage.solve_dg) from the design card it was started with - and publishes it,
signed with its own key, on `local/<i>` (a put, and a queryable that answers it again).  The
manager gathers one per DG before it serves its first config (:func:`collect`, in a child
process of its own: the manager forks its solver process before it opens any Zenoh session),
re-checks every one against its own model of the DG (:func:`review`: the signature, the
grid it was solved for, then codesign.local_stage.check, numpy only - a forged, stale or
wrong certificate is refused with the figure that fails it) and runs only the global stage
on the accepted gains (:func:`adopt`); a refused or missing DG keeps the manager's own local
stage (the starting design's K0, its certificate re-solved by the manager), named in the
record.  The records go to manager.json (`local_stages`) and the manager's log.

Thread model: :func:`publish_own` runs on the controller's main thread during setup (its
queryable answers on a Zenoh callback thread from a prepared payload); :func:`collect` runs
in a spawned child process with its own client session; :func:`review` and :func:`adopt` are
pure (no Zenoh).
"""

from __future__ import annotations

import hashlib
import hmac
import time

import msgspec
import numpy as np

from . import protocol as P
from . import security

COLLECT_TIMEOUT_S = 30.0  # [s] the manager waits at most this long for every DG's local stage


def grid_digest(grid) -> str:
    """The digest of a grid (its MessagePack): a DG that solved for another grid shows."""
    return hashlib.blake2b(msgspec.msgpack.encode(grid), digest_size=12).hexdigest()


def problem_of(scenario, design=None):
    """The Problem a local stage is solved and re-checked in: the scenario's declared load
    states, tight sector and operating points (codesign.pipeline.Designer.problem), with the
    design's options when given."""
    from codesign.pipeline import Designer, designer_for

    return (designer_for(design) if design is not None and design.options is not None else Designer()).problem(scenario)


def own_stage(scenario, i: int, key: bytes | None) -> P.LocalStageMsg:
    """DG i's local stage solved here (codesign.local_stage.solve_dg), as a signed message
    (DG i's own key; unsigned without one).  Raises codesign DesignError when DG i has none."""
    from codesign.local_stage import solve_dg

    p = problem_of(scenario)
    st = solve_dg(p, i)
    msg = P.LocalStageMsg(P.SCHEMA_VERSION, i, st.K0.tolist(), st.P.tolist(), st.tau, st.gamma, st.inputs.a,
                          st.inputs.b, st.inputs.head, st.solve_s, grid_digest(scenario.grid),
                          controller=security.controller_identity(i))
    return security.sign(msg, key) if key else msg


def review(p, grid, msg: P.LocalStageMsg, master: bytes | None) -> dict:
    """The manager's verdict on one published local stage: its signature (DG i's key derived
    from the master key; without a master key nothing is signed), the grid it was solved for,
    then the certificate itself (codesign.local_stage.check against the manager's problem p).
    Returns the record: dg, accepted, why, and the figures."""
    from codesign.local_stage import check

    i = int(msg.dg)
    rec = {"dg": i, "accepted": False, "why": "", "K0": list(msg.K0), "gamma": msg.gamma, "solve_s": msg.solve_s,
           "controller": msg.controller}
    if not 0 <= i < grid.N:
        rec["why"] = f"dg = {i}: not a DG index in 0..{grid.N - 1}"
        return rec
    if master is not None:
        want = security.controller_identity(i)
        if msg.controller != want:
            rec["why"] = f"signed by {msg.controller!r}, expected {want!r}"
            return rec
        k_i = security.derive_key(master, want)
        if not msg.sig or not hmac.compare_digest(security.tag(msg, k_i), bytes(msg.sig)):
            rec["why"] = "signature does not verify with the key of " + want + (" (unsigned)" if not msg.sig else "")
            return rec
    if msg.why:
        rec["why"] = f"the DG found no local controller of its own: {msg.why}"
        return rec
    if msg.grid_digest != grid_digest(grid):
        rec["why"] = f"solved for another grid (digest {msg.grid_digest}, the manager's {grid_digest(grid)})"
        return rec
    c = check(p, i, msg.K0, msg.P, msg.tau, msg.gamma)
    rec.update(accepted=c.ok, why=c.why, max_eig_F=c.max_eig_F, min_eig_P=c.min_eig_P, gain_used_V=c.gain_used_V,
               headroom_V=c.headroom_V)
    return rec


def adopt(scenario, design, msgs: dict, master: bytes | None):
    """(the design on the DGs' accepted local stages, records): each DG's published stage
    reviewed (:func:`review`); a refused or missing one replaced by the manager's own (the
    starting design's K0 for that DG, its certificate solved here); then the global stage only
    (codesign.pipeline.Designer.global_stage).  Raises codesign DesignError when the global
    stage has no certified design on these gains (the caller keeps its starting design)."""
    from codesign.artifact import Covers
    from codesign.local import LocalLMI
    from codesign.local_stage import LocalStage, dg_inputs
    from codesign.pipeline import designer_for

    dz = designer_for(design)
    p = dz.problem(scenario)
    N = scenario.grid.N
    recs, stages = [], []
    K0_own = np.asarray(design.K0, float)
    lmi = LocalLMI(accept_inaccurate=True)
    for i in range(N):
        m = msgs.get(i)
        rec = review(p, scenario.grid, m, master) if m is not None else {"dg": i, "accepted": False,
                                                                      "why": "no local stage published"}
        recs.append(rec)
        if rec["accepted"]:
            stages.append(LocalStage(i, np.asarray(m.K0, float), np.asarray(m.P, float), float(m.tau), float(m.gamma),
                                     dg_inputs(p, i), float(m.solve_s)))
            continue
        inp = dg_inputs(p, i)
        c = lmi.solve(p.model.A_hat_i(i, K0_own[i]), p.model.C_t[i], p.model.L_t[i], inp.a, inp.b)
        if c is None or not c["max_eig_F"] < 0:
            from codesign.errormodel import DesignError
            raise DesignError("local (manager's own)", f"DG {scenario.grid.dgs[i].name}: its local stage was refused "
                              f"({rec['why']}) and the starting design's K0 has no local certificate here")
        rec["kept"] = "the starting design's K0 (the manager's own local stage)"
        stages.append(LocalStage(i, K0_own[i], np.asarray(c["P"], float), float(c["tau"]), float(c["gamma"]), inp))
    from codesign.local_stage import global_loc

    by = [r["dg"] for r in recs if r["accepted"]]
    t0 = time.perf_counter()
    d = dz.global_stage(scenario, global_loc(p, stages), Covers(basis="redesign", local_by_dgs=by))
    for r in recs:
        r["global_s"] = time.perf_counter() - t0
    return d, recs


def publish_own(session, keys, scenario, i: int, key: bytes | None, log=None):
    """(controller setup) Solve DG i's local stage, put it on local/<i> and declare the
    queryable that answers it again (a manager that starts later asks).  Returns (queryable,
    message); a DG without a local controller of its own publishes that (LocalStageMsg.why), so
    the manager keeps its own for it at once."""
    from codesign.errormodel import DesignError

    try:
        msg = own_stage(scenario, i, key)
    except (DesignError, ValueError, ArithmeticError, np.linalg.LinAlgError) as e:
        # said on the bus too: the manager keeps its own for this DG at once
        if log:
            log(f"no local stage of my own: {e}", "warning")
        msg = P.LocalStageMsg(P.SCHEMA_VERSION, i, [], [], 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, grid_digest(scenario.grid),
                              controller=security.controller_identity(i), why=str(e))
        msg = security.sign(msg, key) if key else msg
    data = P.encode(msg)
    q = session.declare_queryable(keys.local(i), lambda query: query.reply(keys.local(i), data))
    session.put(keys.local(i), data, **P.qos("local"))
    if log and not msg.why:
        log(f"local stage solved in {msg.solve_s:.3f} s: K0 = {np.round(msg.K0, 5).tolist()}, gamma = {msg.gamma:.4g}; "
            f"published on {keys.local(i)}")
    return q, msg


def _collect_main(connect, grid_name, N, timeout, conn):
    """(spawned child) A client session of `connect`: ask local/* until every DG answered or
    `timeout`; send the raw payloads {dg: bytes} back."""
    import zenoh

    from .zsession import client_config

    keys = P.Keys(grid_name)
    got: dict[int, bytes] = {}
    bad: list[str] = []
    t_end = time.monotonic() + timeout
    with zenoh.open(client_config(connect)) as s:
        def on_put(sample):
            _take(sample.payload.to_bytes(), got, bad)

        sub = s.declare_subscriber(f"{keys.base}/local/*", on_put)
        while len(got) < N and time.monotonic() < t_end:
            for r in s.get(f"{keys.base}/local/*", timeout=1.0):
                if r.ok is not None:
                    _take(r.ok.payload.to_bytes(), got, bad)
            if len(got) < N:
                time.sleep(0.2)
        sub.undeclare()
    conn.send((got, bad))
    conn.close()


def _take(data: bytes, got: dict, bad: list) -> None:
    try:
        m = P.decode(data, P.LocalStageMsg)
    except P.ProtocolError as e:
        bad.append(str(e))
        return
    got[int(m.dg)] = data  # the latest of a DG (a restarted controller solves again)


def collect(connect: str | None, grid_name: str, N: int, timeout: float = COLLECT_TIMEOUT_S) -> tuple[dict, list]:
    """({dg: LocalStageMsg}, [malformed payloads' errors]) gathered from the bus within
    `timeout` [s], in a spawned child process (no Zenoh session in this one)."""
    import multiprocessing as mp

    ctx = mp.get_context("spawn")
    parent, child = ctx.Pipe(duplex=False)
    proc = ctx.Process(target=_collect_main, args=(connect, grid_name, N, timeout, child), name="dcmg-local-intake",
                       daemon=True)
    proc.start()
    child.close()
    got, bad = {}, ["the intake process ended without an answer"]
    if parent.poll(timeout + 30.0):
        try:
            got, bad = parent.recv()
        except EOFError:
            pass
    proc.join(5.0)
    if proc.is_alive():
        proc.kill()
    return {i: P.decode(b, P.LocalStageMsg) for i, b in got.items()}, bad
