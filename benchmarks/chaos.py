"""Randomised fault schedules over many seeds (issue 17 item 4).

Runs `dcmg drill --chaos SEED --faults K` (services/chaos.py) for `--paper` seeds on the
paper grid (default 20) and `--big` seeds on the 8-DG grid services/drills/grids/islands8.toml
(default 10), one after the other, in lockstep; each run's drill file is kept
(`<work>/<grid>-<seed>/chaos-<seed>.toml`, replay: `dcmg drill FILE`).  Prints a line per seed
(verdict, its faults, the failed criteria, wall time) and writes the table to
benchmarks/results/chaos.json and docs/chaos.md (between the table markers); a failing seed's
drill file is copied to benchmarks/results/chaos-failures/ so it can be replayed from the
repository.

    .venv/bin/python benchmarks/chaos.py [--paper 20] [--big 10] [--faults 4] [--first 0]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from services.drill_files import load_drill, timeline  # noqa: E402


def _keep(drill: Path, dst: Path) -> None:
    """A failing seed's drill file, its grid named relative to where it is kept (a replay
    from another checkout finds it)."""
    import os
    import re

    text = drill.read_text()
    m = re.search(r'^grid = "(/[^"]+)"$', text, re.M)
    if m:
        rel = os.path.relpath(m.group(1), dst.parent)
        text = text[:m.start(1)] + rel + text[m.end(1):]
    dst.write_text(text)


def run_seed(work: Path, grid: str | None, seed: int, faults: int) -> dict:
    name = f"{grid or 'paper'}-{seed}"
    out = work / name
    cmd = [sys.executable, "-m", "services.drill", "--chaos", str(seed), "--faults", str(faults), "--out", str(out),
           *(["--grid", grid] if grid else [])]
    t0 = time.monotonic()
    p = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=1800)
    wall = time.monotonic() - t0
    drill = out / f"chaos-{seed}.toml"
    row = {"grid": grid or "paper", "seed": seed, "rc": p.returncode, "wall_s": round(wall, 1),
           "command": " ".join(["dcmg drill --chaos", str(seed), "--faults", str(faults),
                                *(["--grid", grid] if grid else [])])}
    try:
        d = load_drill(str(drill))
        row["faults"] = [lab for _, lab in timeline(d) if not lab.startswith(("end of", "start ", "line L"))
                         or "opened" in lab]
    except (ValueError, OSError) as e:
        row["faults"] = [f"(no drill file: {e})"]
    rep_path = out / "report.json"
    if rep_path.exists():
        rep = json.loads(rep_path.read_text())
        row["passed"] = bool(rep.get("passed"))
        row["failed"] = [f"{c['name']}: {c['value']:.4g}" if isinstance(c["value"], float) else f"{c['name']}: {c['value']}"
                         for c in rep.get("criteria", []) if not c["pass"]]
        row["redesigns"] = len(rep.get("reconfigs", []))
        row["band_during"] = (rep.get("band_during") or {}).get("max")
    else:
        row["passed"] = False
        row["failed"] = [f"no report (exit {p.returncode}): {p.stderr.strip().splitlines()[-1:] or ''}"]
    row["_drill"] = drill  # the run's copy (a temporary folder: not in the results)
    return row


def _commit() -> str:
    """The commit the seeds ran on (a '+' when the tree has changes)."""
    try:
        rev = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True,
                             check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=ROOT,
                               capture_output=True, text=True).stdout.strip()
        return rev + ("+" if dirty else "")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def table(rows: list[dict]) -> str:
    lines = ["| grid | seed | verdict | faults (in order) | re-designs | max band during | failed criteria | wall [s] |",
             "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        bd = f"{100 * r['band_during']:.2f} %" if r.get("band_during") is not None else "-"
        failed = ("; ".join(r["failed"]) or "-").replace("|", "\\|")
        lines.append(f"| {r['grid']} | {r['seed']} | {'PASS' if r['passed'] else 'FAIL'} | {'; '.join(r['faults'])} | "
                     f"{r.get('redesigns', '-')} | {bd} | {failed} | {r['wall_s']} |")
    ok = sum(r["passed"] for r in rows)
    lines.append("")
    lines.append(f"{ok} of {len(rows)} seeds pass.")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--paper", type=int, default=20, help="seeds on the paper grid (default 20)")
    ap.add_argument("--big", type=int, default=10, help="seeds on the 8-DG grid islands8 (default 10)")
    ap.add_argument("--faults", type=int, default=4)
    ap.add_argument("--first", type=int, default=0, help="first seed (default 0)")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "chaos.json"))
    ap.add_argument("--doc", default=str(ROOT / "docs" / "chaos.md"))
    ns = ap.parse_args(argv)
    work = Path(tempfile.mkdtemp(prefix="dcmg-chaos-"))
    rows = []
    plan = [(None, s) for s in range(ns.first, ns.first + ns.paper)] + \
           [("islands8", s) for s in range(ns.first, ns.first + ns.big)]
    for n, (grid, seed) in enumerate(plan, 1):
        r = run_seed(work, grid, seed, ns.faults)
        rows.append(r)
        print(f"[{n}/{len(plan)}] {r['grid']:<8} seed {seed:3d}: {'PASS' if r['passed'] else 'FAIL'} "
              f"{r['wall_s']:6.1f} s  {'; '.join(r['faults'])}" + (f"  -- {'; '.join(r['failed'])}" if r["failed"] else ""),
              flush=True)
        drill = r.pop("_drill")
        if not r["passed"] and drill.exists():
            keep = ROOT / "benchmarks" / "results" / "chaos-failures"
            keep.mkdir(parents=True, exist_ok=True)
            _keep(drill, keep / f"{r['grid']}-{seed}.toml")
            r["kept_as"] = str((keep / f"{r['grid']}-{seed}.toml").relative_to(ROOT))
    res = {"faults": ns.faults, "commit": _commit(), "rows": rows, "passed": sum(r["passed"] for r in rows),
           "runs": len(rows)}
    Path(ns.out).parent.mkdir(parents=True, exist_ok=True)
    Path(ns.out).write_text(json.dumps(res, indent=1))
    doc = Path(ns.doc)
    if doc.exists():
        text = doc.read_text()
        a, b = "<!-- table:start -->", "<!-- table:end -->"
        if a in text and b in text:
            text = text[:text.index(a) + len(a)] + "\n" + table(rows) + "\n" + text[text.index(b):]
            doc.write_text(text)
    print(table(rows))
    print(f"wrote {ns.out}" + (f" and {doc}" if doc.exists() else ""))
    return 0 if res["passed"] == res["runs"] else 1


if __name__ == "__main__":
    sys.exit(main())
