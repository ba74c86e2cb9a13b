"""``brachyprep view``: the server's answers on the sample bundle, and the page in a real browser
(headless Chromium driven by Playwright: Debian's /usr/bin/chromium, which .ci/run installs)."""

from __future__ import annotations

import io
import json
import os
import re
import socket
import subprocess
import sys
import threading
import urllib.error
import urllib.request
from pathlib import Path

import numpy as np
import pytest

from brachyprep.benchmarks.common import CHROMIUM, CHROMIUM_ARGS
from brachyprep.cli.main import main
from brachyprep.cli.view import ViewSession, make_server, png_gray, read_run, region_surfaces
from brachyprep.runtime.simulate import Simulator


@pytest.fixture(scope="module")
def served(bundle):
    """A server on a free port for the sample bundle: (base URL, session)."""
    session = ViewSession(bundle)
    server = make_server(session, 0)
    thread = threading.Thread(target=server.serve_forever, kwargs={"poll_interval": 0.05}, daemon=True)
    thread.start()
    yield f"http://127.0.0.1:{server.server_address[1]}", session
    server.shutdown()
    server.server_close()
    session.close()


def _get(url: str) -> tuple[int, bytes, dict]:
    try:
        with urllib.request.urlopen(url, timeout=120) as r:
            return r.status, r.read(), dict(r.headers)
    except urllib.error.HTTPError as e:
        return e.code, e.read(), dict(e.headers)


def _decode_png(data: bytes) -> np.ndarray:
    import matplotlib.image as mpimg

    img = mpimg.imread(io.BytesIO(data), format="png")  # floats in [0, 1]
    return np.rint(np.asarray(img) * 255).astype(np.uint8)


def test_each_region_surface_is_closed_and_encloses_the_region_volume(bundle):
    from brachyprep.runtime.geometry import signed_volumes

    nodes, per = region_surfaces(bundle.tets, bundle.region, len(bundle.region_names))
    P = bundle.points[nodes]
    vols = signed_volumes(bundle.points, bundle.tets)
    for r, tris in enumerate(per):
        assert len(tris), bundle.region_names[r]
        edges = np.sort(np.concatenate([tris[:, [0, 1]], tris[:, [1, 2]], tris[:, [2, 0]]]), axis=1)
        _, count = np.unique(edges, axis=0, return_counts=True)
        assert np.all(count % 2 == 0), bundle.region_names[r]  # closed (a rim shared by several regions: 4)
        a, b, c = P[tris[:, 0]], P[tris[:, 1]], P[tris[:, 2]]
        enclosed = float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)  # outward faces: divergence theorem
        assert enclosed == pytest.approx(float(vols[bundle.region == r].sum()), rel=1e-9)


def test_the_png_writer_round_trips_a_frame():
    img = (np.arange(37 * 53) % 256).astype(np.uint8).reshape(37, 53)
    assert np.array_equal(_decode_png(png_gray(img)), img)


def test_the_scene_lists_the_regions_fixed_nodes_holes_and_planes(served, bundle):
    url, _ = served
    code, body, _ = _get(url + "/api/scene")
    assert code == 200
    sc = json.loads(body)
    assert [r["name"] for r in sc["regions"]] == bundle.region_names
    fixed = bundle.read("/fem/fixed_nodes")
    assert len(sc["fixed_points"]) == 3 * int(np.sum(fixed < len(bundle.points)))
    assert {h["name"] for h in sc["holes"]} == {str(n) for n in bundle.read("/template/hole_names")}
    assert {h["name"] for h in sc["holes"] if h["over_target"]} == {
        str(n) for n in bundle.read("/template/holes_over_target")
    }
    assert np.allclose(sc["trus_planes"], bundle.read("/images/slice_z"), atol=1e-4)
    n_surface = len(sc["surface_points"]) // 3
    assert max(max(r["triangles"]) for r in sc["regions"]) == n_surface - 1
    code, body, _ = _get(url + "/")
    assert code == 200 and b"brachyprep view" in body and b"/static/app.js" in body


def test_a_move_is_the_simulators_insertion_and_a_retraction_releases(served, bundle):
    url, session = served
    code, body, _ = _get(url + "/api/move?hole=D4&depth=30&restart=1")
    assert code == 200
    st = json.loads(body)
    sim = Simulator(bundle)
    ref = list(sim.insert("D4", 30.0, 0.25))
    assert st["depth"] == 30.0 and st["steps"] == 120
    assert st["axial_force_N"] == pytest.approx(ref[-1].axial_force, abs=1e-12) and st["axial_force_N"] > 0.1
    assert st["contacts"] == len(ref[-1].nodes) > 0
    u = np.asarray(st["u"]).reshape(-1, 3)
    want = sim.displacements(session.surface_nodes)
    assert np.abs(u - want).max() < 1e-4 and st["u_max_mm"] > 0.01
    assert np.allclose(np.asarray(st["knots"]).reshape(-1, 3), ref[-1].knots, atol=1e-4)
    assert len(st["history"]) == 121 and st["history"][-1][0] == 30.0
    # the page holds the first 121 points: only the new ones come
    code, body, _ = _get(url + f"/api/move?hole=D4&depth=10&epoch={st['epoch']}&since=121")
    back = json.loads(body)
    assert back["history_from"] == 121 and len(back["history"]) == 80 and back["history_len"] == 201
    assert back["contacts"] < st["contacts"] and back["depth"] == 10.0


def test_a_trus_frame_shows_the_deformed_tissue_and_the_needle(served, bundle):
    url, session = served
    _get(url + "/api/move?hole=D4&depth=0&restart=1")
    code, before, h0 = _get(url + "/api/trus.png?z=20")
    assert code == 200 and h0["Content-Type"] == "image/png"
    _get(url + "/api/move?hole=D4&depth=30")
    code, after, h1 = _get(url + "/api/trus.png?z=20")
    a, b = _decode_png(before), _decode_png(after)
    assert a.shape == b.shape == tuple(bundle.read("/images/pixels").shape[1:])
    assert float(np.mean(a != b)) > 0.005 and h0["X-Trus-Digest"] != h1["X-Trus-Digest"]
    assert float(h1["X-Trus-Z"]) == 20.0
    code, _, h2 = _get(url + "/api/trus.png")  # the plane behind the tip
    tip_z = session._state["tip"][2]
    assert code == 200 and float(h2["X-Trus-Z"]) <= tip_z + 1e-3


@pytest.mark.parametrize(
    "path, code, match",
    [
        ("/api/move?hole=Z99&depth=5", 400, "template hole 'Z99' is not in this bundle's template"),
        ("/api/move?hole=D4&depth=abc", 400, "could not convert"),
        ("/api/move?hole=D4&depth=nan", 400, "is not a number"),
        ("/static/../view.py", 404, "no such file"),
        ("/static/vendor/LICENSE-three.txt", 404, "no such file"),
        ("/etc/passwd", 404, "no such page"),
    ],
)
def test_bad_requests_are_refused_with_the_reason(served, path, code, match):
    url, _ = served
    got, body, _ = _get(url + path)
    assert got == code and match in json.loads(body)["error"]


def test_a_busy_port_is_one_line_and_exit_2(sample_bundle, capsys):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        assert main(["view", str(sample_bundle), "--no-browser", "--port", str(port)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"cannot listen on 127.0.0.1:{port}" in err[0] and "--port 0" in err[0]


def test_a_folder_that_is_not_a_run_is_one_line_and_exit_2(sample_bundle, tmp_path, capsys):
    assert main(["view", str(sample_bundle), str(tmp_path), "--no-browser"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "run.json: not found" in err[0] and "brachyprep simulate -o RUN_DIR" in err[0]


def test_a_run_folder_plays_back_its_recorded_forces(bundle, sample_bundle, tmp_path):
    run = tmp_path / "run"
    assert main(["simulate", str(sample_bundle), "--hole", "C3", "--depth", "20", "-o", str(run), "-q"]) == 0
    info = read_run(run)
    assert info["hole"] == "C3" and len(info["depth_mm"]) == 80
    session = ViewSession(bundle, run=info)
    try:
        session.move("C3", 0.0, restart=True)
        live = [session.move("C3", d)["axial_force_N"] for d in info["depth_mm"]]
    finally:
        session.close()
    # forces.csv keeps 6 significant digits
    assert np.allclose(live, info["axial_force_N"], rtol=1e-5, atol=1e-9) and max(live) > 0.05
    # a run of another bundle is refused
    meta = json.loads((run / "run.json").read_text())
    meta["build_key"] = "0" * 64
    (run / "run.json").write_text(json.dumps(meta))
    with pytest.raises(Exception, match="was simulated on another bundle"):
        ViewSession(bundle, run=read_run(run))


def _have_browser() -> bool:
    import importlib.util

    return importlib.util.find_spec("playwright") is not None and Path(CHROMIUM).exists()


@pytest.mark.skipif(not _have_browser() and not os.environ.get("CI"), reason="needs playwright and Chromium")
def test_the_page_in_a_browser_follows_the_slider_with_forces_and_trus(sample_bundle, tmp_path):
    """Opens the page (with a `simulate` run folder) in headless Chromium, picks D4, moves the depth slider
    to 30 mm: the force readout is the simulator's at 30 mm, the TRUS frame changes, the mesh moves; then
    plays the run back, which matches its recorded forces; and the console has no errors.  The screenshot
    is kept (``BRACHYPREP_TEST_ARTIFACTS``, else the test's folder)."""
    from playwright.sync_api import sync_playwright

    run = tmp_path / "run"
    assert main(["simulate", str(sample_bundle), "--hole", "C3", "--depth", "10", "-o", str(run), "-q"]) == 0
    proc = subprocess.Popen(
        [sys.executable, "-m", "brachyprep.cli", "view", str(sample_bundle), str(run), "--no-browser"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        line = proc.stdout.readline()
        m = re.search(r"http://127\.0\.0\.1:\d+/", line)
        assert m, (line, proc.stderr.read() if proc.poll() is not None else "")
        url = m.group(0)
        problems: list[str] = []
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
            page = browser.new_page(viewport={"width": 1400, "height": 800})
            page.on("console", lambda msg: problems.append(msg.text) if msg.type == "error" else None)
            page.on("pageerror", lambda exc: problems.append(str(exc)))
            page.goto(url)
            page.wait_for_selector("#status[data-ready='1']", timeout=120_000)
            assert page.input_value("#hole") == "C3"  # the run's hole
            page.select_option("#hole", "D4")  # the select drives the simulator
            page.wait_for_function("window.viewer.state && window.viewer.state.hole === 'D4'", timeout=60_000)
            page.wait_for_function("document.getElementById('trus').dataset.digest", timeout=120_000)
            force0 = page.text_content("#axial")
            digest0 = page.get_attribute("#trus", "data-digest")
            pos0 = page.evaluate("Array.from(window.viewer.state.u.slice(0, 3))")
            page.eval_on_selector("#depth", "e => { e.value = 30; e.dispatchEvent(new Event('input')); }")
            page.wait_for_function(
                "window.viewer.state.depth === 30 && "
                "document.getElementById('trus').dataset.seq === String(window.viewer.state.seq)",
                timeout=120_000,
            )
            force = page.text_content("#axial")
            digest = page.get_attribute("#trus", "data-digest")
            u_max = float(page.text_content("#umax"))
            page.select_option("#clip-axis", "0")  # the clip plane and a region toggle draw without errors
            assert not page.is_checked("[data-region='box']")  # the outer box starts hidden
            page.check("[data-region='box']")
            page.uncheck("[data-region='urethra']")
            page.wait_for_timeout(200)
            shots = Path(os.environ.get("BRACHYPREP_TEST_ARTIFACTS") or tmp_path)
            shots.mkdir(parents=True, exist_ok=True)
            page.screenshot(path=str(shots / "view_D4_30mm.png"))
            page.click("#play-run")  # back to C3, from outside the tissue: the run's 40 steps
            page.wait_for_function("window.viewer.runDifference !== undefined", timeout=120_000)
            replay = page.evaluate("[window.viewer.runDifference, window.viewer.state.hole, window.viewer.state.depth]")
            page_errors = page.evaluate("window.viewer.errors")
            browser.close()
        ref = list(Simulator(sample_bundle).insert("D4", 30.0, 0.25))[-1].axial_force
        assert force0 == "0.000" and force == f"{ref:.3f}" and ref > 0.1
        assert digest and digest != digest0
        assert u_max > 0.01 and pos0 == [0, 0, 0]
        assert replay[1:] == ["C3", 10.0] and replay[0] < 1e-5  # forces.csv keeps 6 digits
        assert problems == [] and page_errors == []
        assert (shots / "view_D4_30mm.png").stat().st_size > 10_000
    finally:
        proc.terminate()
        proc.wait(timeout=30)
