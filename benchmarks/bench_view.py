"""How fast ``brachyprep view`` follows an insertion: page updates per second on the sample.

    python -m brachyprep.benchmarks.bench_view [--bundle B] [--hole D4] [--no-browser]

Each update is one ``/api/move`` round trip at 0.25 mm further along the hole (the simulator's steps,
the surface nodes' displacements, the state as JSON), D4 from outside the tissue to the end of its
path.  Rows:

* server alone: a Python client on the same machine asking for the moves one after another (the
  ceiling: no page, no TRUS);
* server with TRUS: the same, with a second client asking for the frame of the plane behind the tip
  continuously (as the page does, one request at a time): moves/s and TRUS frames/s;
* the page: headless Chromium (Debian's, SwiftShader WebGL on the CPU, so the browser's drawing
  shares the 2 cores with the server) playing the insertion with its *play* button: the page's
  updates/s (states applied: readouts, plot, surfaces), its 3D draws/s (at most one a display frame,
  and on a software WebGL one every 50 ms), its TRUS frames/s (one request at a time, at most one
  every 100 ms) and the median round trip.

The issue's bar is 20 updates/s on the sample.  The machine and thread settings are printed above
the table; times are medians over the insertion; each page row is the median of ``--repeats`` runs
(by updates/s; the range is in its label), since the page's rate varies from run to run here.
"""

from __future__ import annotations

import argparse
import json
import re
import statistics
import subprocess
import sys
import tempfile
import threading
import time
import urllib.request
from pathlib import Path

import numpy as np

from brachyprep.benchmarks.common import CHROMIUM, CHROMIUM_ARGS, machine_info, table


def _sample_bundle(tmp: Path) -> Path:
    from brachyprep.pipeline.engine.build import build
    from brachyprep.samples.generate import sample_dir

    return build(sample_dir(), outdir=tmp / "sample").outdir / "bundle.vtkhdf"


def _get(url: str) -> bytes:
    with urllib.request.urlopen(url, timeout=120) as r:
        return r.read()


def _server_rows(bundle_path: Path, hole: str) -> list[list]:
    from brachyprep.cli.view import ViewSession, make_server
    from brachyprep.runtime.bundle import open_bundle

    rows = []
    with open_bundle(bundle_path) as bundle:
        session = ViewSession(bundle)
        server = make_server(session, 0)
        threading.Thread(target=server.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True).start()
        url = f"http://127.0.0.1:{server.server_address[1]}"
        session.warm()  # every plane's tables, as `brachyprep view` makes them while the page loads
        deepest = session.max_depth(hole)
        depths = np.arange(0.25, deepest + 1e-9, 0.25)
        for with_trus in (False, True):
            _get(f"{url}/api/move?hole={hole}&depth=0&restart=1")
            _get(f"{url}/api/trus.png")  # the synthesiser's tables for the first plane: not in the timing
            stop = threading.Event()
            frames: list[float] = []

            def trus_loop() -> None:
                while not stop.is_set():
                    t0 = time.perf_counter()
                    _get(f"{url}/api/trus.png")
                    frames.append(time.perf_counter() - t0)

            worker = threading.Thread(target=trus_loop, daemon=True) if with_trus else None
            if worker is not None:
                worker.start()
            times = []
            t_start = time.perf_counter()
            for d in depths:
                t0 = time.perf_counter()
                _get(f"{url}/api/move?hole={hole}&depth={d:.2f}")
                times.append(time.perf_counter() - t0)
            wall = time.perf_counter() - t_start
            stop.set()
            if worker is not None:
                worker.join()
            rows.append(
                [
                    "server with TRUS" if with_trus else "server alone",
                    len(depths),
                    len(depths) / wall,
                    1e3 * statistics.median(times),
                    1e3 * float(np.percentile(times, 95)),
                    len(frames) / wall if with_trus else float("nan"),
                    1e3 * statistics.median(frames) if frames else float("nan"),
                    float("nan"),
                ]
            )
        server.shutdown()
        server.server_close()
        session.close()
    return rows


def _page_row(bundle_path: Path, hole: str, trus: bool) -> list:
    from playwright.sync_api import sync_playwright

    proc = subprocess.Popen(
        [sys.executable, "-m", "brachyprep.cli", "view", str(bundle_path), "--no-browser"],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        m = re.search(r"http://127\.0\.0\.1:\d+/", proc.stdout.readline())
        assert m, "the viewer printed no URL"
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
            page = browser.new_page(viewport={"width": 1400, "height": 800})
            errors: list[str] = []
            page.on("console", lambda msg: errors.append(msg.text) if msg.type == "error" else None)
            page.goto(m.group(0))
            page.wait_for_selector("#status[data-ready='1']", timeout=120_000)
            if page.input_value("#hole") != hole:
                page.select_option("#hole", hole)
                page.wait_for_function(f"window.viewer.state && window.viewer.state.hole === '{hole}'")
            page.wait_for_function("document.getElementById('trus').dataset.digest", timeout=120_000)
            while True:  # the server's TRUS planes warmed, as a user who waited a few seconds finds them
                st = json.loads(_get(m.group(0) + "api/status"))
                if st["trus_planes_ready"] >= st["trus_planes"]:
                    break
                time.sleep(0.2)
            if not trus:
                page.uncheck("#trus-on")
            before = page.evaluate(
                "({moves: window.viewer.stats.moves, trus: window.viewer.stats.trus, draws: window.viewer.draws})"
            )
            t0 = time.perf_counter()
            page.click("#play")
            page.wait_for_function(
                "document.getElementById('play').textContent === 'play insertion'", timeout=600_000, polling=100
            )
            wall = time.perf_counter() - t0
            stats = page.evaluate("window.viewer.stats")
            draws = page.evaluate("window.viewer.draws") - before["draws"]
            browser.close()
        moves = stats["moves"] - before["moves"]
        trus = stats["trus"] - before["trus"]
        ms = stats["moveMs"][before["moves"] :]
        tms = stats["trusMs"][before["trus"] :]
        if errors:
            print(f"console errors: {errors[:3]}")
        return [
            "the page (headless Chromium, SwiftShader)" + ("" if trus else ", TRUS frames off"),
            moves,
            moves / wall,
            statistics.median(ms),
            float(np.percentile(ms, 95)),
            trus / wall,
            statistics.median(tms) if tms else float("nan"),
            draws / wall,
        ]
    finally:
        proc.terminate()
        proc.wait(timeout=30)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--bundle", type=Path, default=None, help="a bundle (default: build the sample)")
    ap.add_argument("--hole", default="D4")
    ap.add_argument("--no-browser", action="store_true", help="the server rows only")
    ap.add_argument("--json", type=Path, default=None, help="also write the numbers here")
    ap.add_argument("--repeats", type=int, default=3, help="page runs per row; the median run is shown")
    args = ap.parse_args(argv)
    print(machine_info())
    with tempfile.TemporaryDirectory() as tmp:
        bundle = args.bundle or _sample_bundle(Path(tmp))
        rows = _server_rows(bundle, args.hole)
        if not args.no_browser:
            for trus in (True, False):
                runs = [_page_row(bundle, args.hole, trus=trus) for _ in range(args.repeats)]
                runs.sort(key=lambda r: r[2])
                mid = runs[len(runs) // 2]  # the run with the median updates/s
                mid[0] += f", median of {len(runs)} (updates/s {runs[0][2]:.1f}-{runs[-1][2]:.1f})"
                rows.append(mid)
    print(f"hole {args.hole}, 0.25 mm per update, from outside the tissue to the end of its path")
    headers = [
        "client",
        "updates",
        "updates/s",
        "round trip ms (median)",
        "p95 ms",
        "TRUS frames/s",
        "TRUS ms",
        "3D draws/s",
    ]
    print(table(headers, rows))
    if args.json is not None:
        args.json.write_text(json.dumps({"rows": [dict(zip(headers, r)) for r in rows]}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
