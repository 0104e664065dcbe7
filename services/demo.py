"""The README's main job (`./dev.sh demo`): the paper's benchmark end to end.

Runs each step through the same CLI a user types, so what the demo shows is what
the commands do, and writes `summary.md` next to the outputs.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from services.cli import main as dcmg


def _step(title: str, argv: list[str], log: list[str]) -> None:
    print(f"\n=== {title}\n$ dcmg {' '.join(argv)}", flush=True)
    t0 = time.perf_counter()
    rc = dcmg(argv)
    dt = time.perf_counter() - t0
    log.append(f"| {title} | `dcmg {' '.join(argv)}` | {'ok' if rc == 0 else f'exit {rc}'} | {dt:.1f} s |")
    if rc != 0:
        raise SystemExit(f"demo: step '{title}' failed with exit code {rc}")


def _stage_table(m: dict) -> list[str]:
    rows = ["| event | max deviation | settling into ±1 % [s] | end-of-stage error | sharing spread at end |",
            "|---|---|---|---|---|"]
    for s in m["stages"]:
        st = s["settling_time_to_final"]
        rows.append(f"| {s['event']} | {100 * s['max_dev_rel']:.2f} % | "
                    f"{'-' if st is None else f'{st:.3f}'} | {100 * s['end_error_rel']:.3f} % | "
                    f"{100 * s['sharing_spread_end']:.2f} % |")
    return rows


def run(out: Path, live: bool = True) -> int:
    out.mkdir(parents=True, exist_ok=True)
    log = ["| step | command | result | wall time |", "|---|---|---|---|"]
    design = out / "design.json"
    _step("co-design (robust, soft graph)",
          ["design", "--scenario", "paper", "--graph", "soft", "--out", str(design)], log)
    _step("co-design (robust, hard graph)",
          ["design", "--scenario", "paper", "--graph", "hard", "--out", str(out / "design-hard.json")], log)
    _step("independent verification", ["verify", str(design), "--report", str(out / "verify.json")], log)
    _step("offline simulation: the paper's controller beside droop",
          ["simulate", "--scenario", "paper", "--design", str(design), "--redesign",
           "--out", str(out / "offline"), "--quiet"], log)
    if live:
        _step("multi-process run over Zenoh (lockstep, loopback)",
              ["up", "--scenario", "paper", "--mode", "lockstep", "--design", str(design),
               "--out", str(out / "live")], log)
    m = json.loads((out / "offline" / "metrics.json").read_text())
    v = json.loads((out / "verify.json").read_text()) if (out / "verify.json").exists() else {}
    lines = ["# dcmg demo: the paper benchmark", "", *log, "",
             "## Offline run of the paper's load sequence, co-designed controller", "", *_stage_table(m)]
    for name, cm in m.get("comparison", {}).items():
        lines += ["", f"## Same sequence, {name} baseline", "", *_stage_table(cm)]
    if v:
        lines += ["", "## Verification", "", "```", json.dumps(v.get("summary", v), indent=2)[:4000], "```"]
    (out / "summary.md").write_text("\n".join(lines) + "\n")
    print(f"\ndemo: wrote {out / 'summary.md'} and the run directories under {out}")
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="dcmg-demo", description=__doc__.splitlines()[0])
    p.add_argument("--out", default="out/paper")
    p.add_argument("--offline-only", action="store_true", help="skip the multi-process run")
    ns = p.parse_args(argv)
    return run(Path(ns.out), live=not ns.offline_only)


if __name__ == "__main__":
    sys.exit(main())
