"""The live dashboard in a real headless browser: `dcmg up --dashboard 127.0.0.1:<port>` (a
real lockstep run of the paper grid, every process on loopback), Debian's Chromium driven by
Playwright (executable /usr/bin/chromium: Playwright's own browser downloads are never used),
the page loaded, its scope fed by the telemetry stream, a screenshot taken.

Not skippable: without /usr/bin/chromium or the playwright package the test fails and says
what to install (`./dev.sh test` installs both).  DCMG_DASHBOARD_SHOT=PATH also writes the
screenshot there (the README's docs/img/dashboard.png:
``DCMG_DASHBOARD_SHOT=docs/img/dashboard.png ./dev.sh test tests/services/test_dashboard.py``)."""

from __future__ import annotations

import json
import os
import shutil
import struct
from pathlib import Path

import pytest

from services.zsession import free_port

from .conftest import ROOT, launcher, launcher_log, wait_for

CHROMIUM = "/usr/bin/chromium"
FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync"]
SAMPLES = 300  # telemetry points the page must have received (every 5th tick: 1.5 s of plant time)


def png_size(path: Path) -> tuple[int, int]:
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and data[12:16] == b"IHDR", f"{path} is not a PNG"
    return struct.unpack(">II", data[16:24])


def browser_context(pw, profile: Path):
    if not os.path.exists(CHROMIUM):
        pytest.fail(f"{CHROMIUM} is missing: this test needs Debian's Chromium "
                    f"(apt-get install chromium; ./dev.sh test installs it when run as root)")
    return pw.chromium.launch_persistent_context(
        str(profile), executable_path=CHROMIUM, headless=True, args=FLAGS,
        viewport={"width": 1400, "height": 1000})


def wait_page(page, cond: str, timeout: float, tmp_path: Path) -> None:
    """Until the page's JavaScript `cond` holds; on timeout a failure with what the page and
    the launcher had."""
    from playwright.sync_api import TimeoutError as PwTimeout

    try:
        page.wait_for_function(cond, timeout=timeout * 1000)
    except PwTimeout:
        state = page.evaluate("JSON.stringify(window.dcmg && {samples: dcmg.samples, frames: dcmg.frames, "
                              "connected: dcmg.connected, dgs: dcmg.dgs, epoch: dcmg.epoch, "
                              "t: dcmg.last && dcmg.last.t, counters: dcmg.last && dcmg.last.counters})")
        pytest.fail(f"after {timeout} s the page still lacks {cond}: {state}\n"
                    f"launcher: {launcher_log(tmp_path)[-1500:]}")


def test_the_dashboard_in_a_headless_browser(tmp_path):
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        pytest.fail("the playwright package is missing: pip install -e '.[test]' (./dev.sh test does)")
    import zenoh

    from services.zsession import client_config

    port = free_port()
    with launcher(tmp_path, "--mode", "lockstep", "--duration", "60", "--record", "essential",
                  "--dashboard", f"127.0.0.1:{port}") as (proc, ep, out):
        page_url = f"http://127.0.0.1:{port}/"

        def up():
            assert proc.poll() is None, launcher_log(tmp_path)[-3000:]
            try:
                import urllib.request

                with urllib.request.urlopen(page_url + "api/health", timeout=1) as r:
                    return json.loads(r.read())["ok"]
            except OSError:
                return False

        wait_for(up, 30, "the dashboard's HTTP server")
        errors: list[str] = []
        with sync_playwright() as pw:
            ctx = browser_context(pw, tmp_path / "chromium-profile")
            try:
                page = ctx.new_page()
                page.on("pageerror", lambda e: errors.append(str(e)))
                page.goto(page_url)
                wait_page(page, f"window.dcmg && window.dcmg.samples > {SAMPLES} && window.dcmg.dgs.length == 4 "
                                f"&& window.dcmg.dgs.every(d => d.state == 'running') && window.dcmg.epoch >= 1",
                          45, tmp_path)
                shot = tmp_path / "dashboard.png"
                page.screenshot(path=str(shot), full_page=True)
                # a malformed telemetry sample through the router: counted and dropped, the page goes on
                with zenoh.open(client_config(ep)) as s:
                    s.put("dcmg/paper/telemetry", b"\x93not a telemetry sample")
                    n0 = page.evaluate("window.dcmg.samples")
                    wait_page(page, "window.dcmg.last.counters.malformed >= 1", 10, tmp_path)
                wait_page(page, f"window.dcmg.samples > {n0 + 20}", 20, tmp_path)
                info = page.evaluate("""() => ({
                    dcmg: {samples: dcmg.samples, frames: dcmg.frames, errors: dcmg.errors, dgCount: dcmg.dgCount,
                           dgs: dcmg.dgs, links: dcmg.links.length, epoch: dcmg.epoch},
                    rows: [...document.querySelectorAll('#dgs tbody tr')].map(tr => tr.cells[0].textContent),
                    states: [...document.querySelectorAll('#dgs tbody tr .state')].map(e => e.textContent),
                    nodes: document.querySelectorAll('#phys circle').length,
                    lines: document.querySelectorAll('#phys line').length,
                    comm: [...document.querySelectorAll('#comm line')].map(l => l.getAttribute('class')),
                    bad: document.getElementById('bad').textContent,
                    redesigns: document.querySelectorAll('#redesigns tbody tr').length,
                    // pixels of DG1's trace colour (#4fa3ff) in the voltage plot: the plot drew data
                    traced: (() => { const c = document.getElementById('vplot');
                        const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data; let n = 0;
                        for (let i = 0; i < d.length; i += 4)
                            if (Math.abs(d[i] - 79) + Math.abs(d[i+1] - 163) + Math.abs(d[i+2] - 255) < 60) n++;
                        return n; })(),
                })""")
            finally:
                ctx.close()
        assert not errors, errors
        d = info["dcmg"]
        assert d["samples"] > SAMPLES and d["frames"] > 10 and d["errors"] == 0
        assert d["dgCount"] == 4 and [x["name"] for x in d["dgs"]] == ["DG1", "DG2", "DG3", "DG4"]
        assert info["rows"] == ["DG1", "DG2", "DG3", "DG4"] and info["states"] == ["running"] * 4
        assert info["nodes"] == 4 and info["lines"] == 4  # the physical graph: 4 DGs, 4 lines
        assert len(info["comm"]) >= 3 and "active" in info["comm"]  # the designed links, live
        assert info["redesigns"] >= 1 and d["epoch"] >= 1
        assert "malformed" in info["bad"], info["bad"]
        assert info["traced"] > 200, info["traced"]
        w, h = png_size(shot)
        assert w >= 1400 and h >= 1000 and shot.stat().st_size > 50_000, (w, h, shot.stat().st_size)
        target = os.environ.get("DCMG_DASHBOARD_SHOT")
        if target:
            dst = Path(target) if os.path.isabs(target) else ROOT / target
            dst.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(shot, dst)
    # stopped with the others by the launcher's stop (SIGINT to the launcher: SIGTERM to each child)
    run = json.loads((out / "run.json").read_text())
    assert run["children"].get("dashboard") == 0, run["children"]
    assert "serving http://127.0.0.1:" in (out / "logs" / "dashboard.log").read_text()
