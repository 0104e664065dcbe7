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


def run(out: Path) -> int:
    out.mkdir(parents=True, exist_ok=True)
    log = ["| step | command | result | wall time |", "|---|---|---|---|"]
    _step("droop baseline, paper load sequence",
          ["simulate", "--scenario", "paper", "--controller", "droop", "--out", str(out / "droop"), "--quiet"], log)
    m = json.loads((out / "droop" / "metrics.json").read_text())
    lines = ["# dcmg demo: the paper benchmark", "", *log, "", "## Droop baseline, per event", "",
             "| event | max deviation | settling into ±1 % [s] | end-of-stage error | sharing spread at end |",
             "|---|---|---|---|---|"]
    for s in m["stages"]:
        st = s["settling_time_to_final"]
        lines.append(f"| {s['event']} | {100 * s['max_dev_rel']:.2f} % | "
                     f"{'-' if st is None else f'{st:.3f}'} | {100 * s['end_error_rel']:.3f} % | "
                     f"{100 * s['sharing_spread_end']:.2f} % |")
    (out / "summary.md").write_text("\n".join(lines) + "\n")
    print(f"\ndemo: wrote {out / 'summary.md'} and the run directories under {out}")
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="dcmg-demo", description=__doc__.splitlines()[0])
    p.add_argument("--out", default="out/paper")
    ns = p.parse_args(argv)
    return run(Path(ns.out))


if __name__ == "__main__":
    sys.exit(main())
