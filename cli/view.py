"""``brachyprep view BUNDLE [RUN_DIR]``: an interactive page for a bundle, served from this machine.

The page (``cli/viewer/``: plain HTML and one ES module over three.js, vendored in
``cli/viewer/vendor/`` with its licence, so it works offline) shows the regions' surfaces (toggle,
opacity, a clip plane), the fixed nodes and the template holes.  Pick a hole and drag the depth slider
(or press *play*, or play a ``brachyprep simulate`` RUN_DIR) and the server drives
:class:`brachyprep.runtime.simulate.Simulator` to that depth, 0.25 mm a step as ``simulate`` does, and
returns the needle's knots, the surface nodes' displacements (mm, scene frame), the base force and its
history; the TRUS frame of the plane behind the tip (or a chosen plane) comes from
:class:`brachyprep.runtime.trus.TrusSynthesizer` as a PNG, in its own request, so a slow frame never
holds the mesh back.

Why this stack: the runtime is Python, and a step is < 1 ms, so the page talks to it directly over
HTTP on 127.0.0.1 (the standard library's threading server: nothing to install, nothing listening
beyond this machine); three.js draws a few thousand triangles with WebGL in any browser and is one
750 kB file.  trame (VTK in the browser) would bring a websocket server, Vue and vtk.js for the same
picture.

Endpoints: ``/`` (the page), ``/static/NAME``, ``/api/scene`` (JSON: regions, surfaces, fixed nodes,
holes, the TRUS planes, the run), ``/api/move?hole=D4&depth=30`` (JSON: the state at that depth),
``/api/trus.png?z=Z`` (the frame; ``z`` omitted: the plane behind the tip).
"""

from __future__ import annotations

import argparse
import csv
import hashlib
import json
import logging
import math
import struct
import threading
import time
import zlib
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from urllib.parse import parse_qs, urlparse

import numpy as np

from brachyprep.runtime.errors import BrachyprepError, ConfigError

log = logging.getLogger(__name__)

#: the page's files (name -> content type); nothing else is served
STATIC = {
    "index.html": "text/html; charset=utf-8",
    "app.js": "text/javascript; charset=utf-8",
    "vendor/three.module.min.js": "text/javascript; charset=utf-8",
    "vendor/OrbitControls.min.js": "text/javascript; charset=utf-8",
}
VIEWER_DIR = Path(__file__).with_name("viewer")
#: the tip depth (mm) the slider moves between server steps, as ``brachyprep simulate``'s default --speed
STEP_MM = 0.25
#: decimals of the mm values in the JSON
DECIMALS = 4  # mm in the JSON: 0.1 um, far below anything the page can show


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("bundle", type=Path, help="a bundle file (bundle.vtkhdf) or a build output folder holding one")
    p.add_argument(
        "run_dir",
        type=Path,
        nargs="?",
        default=None,
        help="a `brachyprep simulate` run folder to play (its hole, settings and recorded forces)",
    )
    p.add_argument("--port", type=int, default=0, help="TCP port on 127.0.0.1 (default 0: a free one)")
    p.add_argument("--no-browser", action="store_true", help="print the URL only; do not open a browser")
    p.add_argument(
        "--needle", choices=["flexible", "rigid"], default=None, help="needle model (default: the run's, or flexible)"
    )
    p.add_argument(
        "--contact",
        choices=["footprint", "node"],
        default=None,
        help="contact model (default: the run's, or footprint)",
    )


def png_gray(img: np.ndarray) -> bytes:
    """A grayscale uint8 image (R, C) as PNG bytes (zlib level 1: ~1 ms for a TRUS frame; matplotlib's
    writer is ~10x slower and the page asks for frames continuously)."""
    img = np.ascontiguousarray(img, dtype=np.uint8)
    rows, cols = img.shape
    raw = np.empty((rows, cols + 1), np.uint8)
    raw[:, 0] = 0  # filter type None per row
    raw[:, 1:] = img

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    header = struct.pack(">IIBBBBB", cols, rows, 8, 0, 0, 0, 0)
    return (
        b"\x89PNG\r\n\x1a\n"
        + chunk(b"IHDR", header)
        + chunk(b"IDAT", zlib.compress(raw.tobytes(), 1))
        + chunk(b"IEND", b"")
    )


def region_surfaces(tets: np.ndarray, region: np.ndarray, n_regions: int) -> tuple[np.ndarray, list[np.ndarray]]:
    """The boundary of each region: (surface node ids (s,), per region its triangles (t_r, 3) as indices
    into the surface nodes).  A face is on region r's boundary where one of its tets is in r and the
    other is not (or there is none: the box)."""
    tets = np.asarray(tets, np.int64)
    local = np.array([[1, 2, 3], [0, 3, 2], [0, 1, 3], [0, 2, 1]])
    faces = tets[:, local].reshape(-1, 3)
    owner = np.repeat(np.arange(len(tets)), 4)
    key = np.sort(faces, axis=1)
    _, inv, count = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    inv = inv.reshape(-1)
    # the region on the other side of each face (-1: none)
    first = np.full(len(count), -1, np.int64)
    second = np.full(len(count), -1, np.int64)
    order = np.argsort(inv, kind="stable")
    starts = np.r_[0, np.cumsum(count)[:-1]]
    first[:] = owner[order[starts]]
    two = count == 2
    second[two] = owner[order[starts[two] + 1]]
    r_face = region[owner]
    other_tet = np.where(owner == first[inv], second[inv], first[inv])
    other = np.where(other_tet >= 0, region[np.maximum(other_tet, 0)], -1)
    on = other != r_face
    used = np.unique(faces[on])
    index = np.full(int(tets.max()) + 1, -1, np.int64)
    index[used] = np.arange(len(used))
    per = [index[faces[on & (r_face == r)]] for r in range(n_regions)]
    return used, per


def read_run(run_dir: Path) -> dict:
    """A ``brachyprep simulate`` run folder: its run.json settings and the recorded (depth, axial force)."""
    meta_path, csv_path = run_dir / "run.json", run_dir / "forces.csv"
    for p in (meta_path, csv_path):
        if not p.is_file():
            raise ConfigError(
                f"{p}: not found: {run_dir} is not a `brachyprep simulate` run folder",
                hint="give the folder `brachyprep simulate -o RUN_DIR` wrote",
            )
    try:
        meta = json.loads(meta_path.read_text(encoding="utf-8"))
        with csv_path.open(encoding="utf-8", newline="") as fh:
            rows = list(csv.DictReader(fh))
        depth = [float(r["depth_mm"]) for r in rows]
        axial = [float(r["axial_force_N"]) for r in rows]
        hole = str(meta["hole"])
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise ConfigError(
            f"{run_dir}: run.json or forces.csv cannot be read ({type(exc).__name__}: {exc})",
            hint="rerun `brachyprep simulate` to write the run folder again",
        ) from None
    if not depth:
        raise ConfigError(f"{csv_path}: no steps recorded", hint="rerun `brachyprep simulate`")
    return {
        "dir": str(run_dir),
        "hole": hole,
        "needle": meta.get("needle", "flexible"),
        "contact": meta.get("contact", "footprint"),
        "remesh": meta.get("remesh", "relocate"),
        "footprint_sigma_mm": meta.get("footprint_sigma_mm"),
        "build_key": meta.get("build_key"),
        "speed_mm_per_step": float(meta.get("speed_mm_per_step", STEP_MM)),
        "depth_mm": depth,
        "axial_force_N": axial,
    }


def _r(a: np.ndarray) -> list:
    return np.round(np.asarray(a, float), DECIMALS).tolist()


class ViewSession:
    """The state behind the page: one simulator, one hole at a time, the depth it is at.

    bundle : an open :class:`~brachyprep.runtime.bundle.Bundle`; run : :func:`read_run`'s dict, or None.
    Thread-safe: the server answers requests on threads; moves are serialised, TRUS frames are made
    from the last move's displacements under their own lock.
    """

    def __init__(self, bundle, *, run: dict | None = None, needle: str | None = None, contact: str | None = None):
        from brachyprep.runtime.simulate import Simulator

        self.bundle = bundle
        self.run = run
        if run is not None and run.get("build_key") and run["build_key"] != bundle.attrs().get("build_key"):
            raise ConfigError(
                f"run folder {run['dir']} was simulated on another bundle (build key {run['build_key'][:12]}, "
                f"this bundle {str(bundle.attrs().get('build_key'))[:12]})",
                hint="view the run with the bundle it was simulated on",
            )
        needle = needle or (run["needle"] if run else "flexible")
        contact = contact or (run["contact"] if run else "footprint")
        extra = {}
        if run and run.get("remesh"):
            extra["remesh"] = run["remesh"]
        if run and run.get("footprint_sigma_mm") and contact == "footprint":
            extra["footprint_sigma"] = float(run["footprint_sigma_mm"])
        self.sim = Simulator(bundle, needle=needle, contact=contact, **extra)
        self.speed = float(run["speed_mm_per_step"]) if run else STEP_MM
        self.synth = None
        if "/images/pixels" in bundle and "/tags/element" in bundle:
            from brachyprep.runtime.trus import TrusSynthesizer

            # one thread: the page's moves need the other core more than a frame needs two
            self.synth = TrusSynthesizer(bundle, threads=1)
        pts = bundle.points
        self.surface_nodes, self.surface_tris = region_surfaces(bundle.tets, bundle.region, len(bundle.region_names))
        self.surface_points = pts[self.surface_nodes]
        self._move_lock = threading.Lock()
        self._closed = False
        self.planes_ready = 0  # TRUS planes whose tables warm() has made
        self._trus_lock = threading.Lock()
        self.hole: str | None = None
        self.depth = 0.0
        self.history: list[tuple[float, float]] = []
        self.seq = 0
        self.epoch = 0  # the seq at which the current hole's history began
        self._state: dict = self._idle_state()
        self._frame: tuple | None = None  # (seq, corner displacements (n, 3), nominal (N, 3), knots, tip): TRUS

    def warm(self) -> None:
        """Make every acquired plane's tables now (:meth:`TrusSynthesizer.warm`), one plane at a time so
        that frames asked for meanwhile come between them.  ``run`` calls it on a background thread while
        the page loads."""
        if self.synth is None:
            return
        for z in self.synth.slice_z:
            if self._closed:
                return
            with self._trus_lock:
                self.synth.warm([float(z)])
            self.planes_ready += 1

    def status(self) -> dict:
        """What the server is at: the hole, depth and seq of the last move, and the TRUS planes made (warm)."""
        planes = 0 if self.synth is None else len(self.synth.slice_z)
        return {
            "hole": self.hole,
            "depth": self.depth,
            "seq": self.seq,
            "trus_planes": planes,
            "trus_planes_ready": self.planes_ready,
        }

    def close(self) -> None:
        self._closed = True
        if self.synth is not None:
            with self._trus_lock:
                self.synth.close()

    # ------------------------------------------------------------------ the scene
    def scene(self) -> dict:
        b, sim = self.bundle, self.sim
        names = [str(n) for n in b.read("/template/hole_names")]
        xy = b.read("/template/hole_xy")
        over = set(sim.holes_over_target)
        fixed = b.read("/fem/fixed_nodes")
        fixed = fixed[fixed < len(b.points)]
        mats = {}
        if "/regions/youngs_modulus" in b:
            mats["youngs_modulus_MPa"] = _r(b.read("/regions/youngs_modulus"))
        box = np.asarray(sim.box, float)
        out = {
            "bundle": str(b.path.name),
            "build_key": b.attrs().get("build_key"),
            "element": b.element,
            "nodes": int(len(b.points)),
            "tets": int(len(b.tets)),
            "regions": [
                {"name": n, "triangles": tri.reshape(-1).tolist(), **{k: v[r] for k, v in mats.items()}}
                for r, (n, tri) in enumerate(zip(b.region_names, self.surface_tris))
            ],
            "surface_points": _r(self.surface_points.reshape(-1)),
            "fixed_points": _r(b.points[fixed].reshape(-1)),
            "holes": [
                {"name": n, "x": float(p[0]), "y": float(p[1]), "over_target": n in over} for n, p in zip(names, xy)
            ],
            "box": _r(box.reshape(-1)),  # (xmin, ymin, zmin, xmax, ymax, zmax) mm
            "entry_z": float(box[0, 2]),
            "needle_diameter_mm": float(sim.needle.diameter),
            "needle": sim.needle_kind,
            "contact": sim.contact,
            "step_mm": self.speed,
            "trus_planes": _r(self.synth.slice_z) if self.synth is not None else [],
            "run": self.run,
        }
        return out

    def max_depth(self, hole: str) -> float:
        return float(self.sim.max_depth(hole))

    # ------------------------------------------------------------------ moves
    def _idle_state(self) -> dict:
        return {
            "seq": 0,
            "hole": None,
            "depth": 0.0,
            "max_depth": None,
            "axial_force_N": 0.0,
            "force_N": [0.0, 0.0, 0.0],
            "contacts": 0,
            "knots": [],
            "u": [0.0] * (3 * len(self.surface_nodes)),
            "u_max_mm": 0.0,
            "history": [],
            "epoch": 0,
            "events": [],
            "steps": 0,
            "step_ms_median": None,
        }

    def move(self, hole: str, depth: float, *, restart: bool = False, since: tuple[int, int] | None = None) -> dict:
        """Drive the needle through ``hole`` to tip ``depth`` mm past the entry face (retracting if it is
        shallower than now), ``self.speed`` mm a step; a new hole (or ``restart``) starts from outside the
        tissue with nothing in contact.  Returns the state (JSON-ready).

        since : (epoch, n): the page already holds the first n (depth, axial force) points of the history
        of that epoch (a hole's insertion since it was chosen): only the later ones are sent
        (``history_from`` says where they start), so an update's size does not grow with the session."""
        if not math.isfinite(depth):
            raise ConfigError(f"depth {depth!r} is not a number", hint="give a depth in mm")
        with self._move_lock:
            sim = self.sim
            hole = str(hole).strip()
            deepest = sim.max_depth(hole)  # ConfigError for a hole not in the template or off the tissue
            if hole != self.hole or restart:
                sim.reset()
                sim.prepare(hole)
                self.hole, self.depth, self.history = hole, 0.0, [(0.0, 0.0)]
                self.seq += 1
                self.epoch = self.seq
                self._frame = None
                self._state = {**self._idle_state(), "seq": self.seq, "hole": hole, "max_depth": deepest}
                self._state.update(history=[[0.0, 0.0]], epoch=self.epoch)
            target = float(min(max(depth, 0.0), deepest))
            n = int(math.ceil(abs(target - self.depth) / self.speed - 1e-9))
            events: list[str] = []
            times = []
            r = None
            for d in np.linspace(self.depth, target, n + 1)[1:]:
                base, R = sim.pose(hole, float(d))
                r = sim.step(base, R, depth=float(d))
                times.append(r.seconds)
                self.history.append((float(d), r.axial_force))
                events += [f"{d:.2f} mm: {e}" for e in r.events]
            self.depth = target
            if r is None:  # no move: the state stands
                return self._with_history(self._state, since)
            corners = sim.displacements(np.arange(len(self.bundle.points)))  # ~1 ms; edge nodes: in trus()
            u = corners[self.surface_nodes]
            self.seq += 1
            self._frame = (self.seq, corners, sim.nominal_points(), r.knots.copy(), r.tip.copy())
            self._state = {
                "seq": self.seq,
                "hole": hole,
                "depth": target,
                "max_depth": deepest,
                "axial_force_N": r.axial_force,
                "force_N": _r(r.force),
                "contacts": int(len(r.nodes)),
                "knots": _r(r.knots.reshape(-1)),
                "tip": _r(r.tip),
                "u": _r(u.reshape(-1)),
                "u_max_mm": float(np.linalg.norm(u, axis=1).max()) if len(u) else 0.0,
                "epoch": self.epoch,
                "events": events,
                "steps": n,
                "step_ms_median": 1e3 * float(np.median(times)),
            }
            return self._with_history(self._state, since)

    def _with_history(self, state: dict, since: tuple[int, int] | None) -> dict:
        start = since[1] if since is not None and since[0] == self.epoch else 0
        start = min(max(start, 0), len(self.history))
        part = [[round(a, 3), round(b, 5)] for a, b in self.history[start:]]
        return {**state, "history": part, "history_from": start, "history_len": len(self.history)}

    # ------------------------------------------------------------------ TRUS
    def trus(self, z: float | None = None) -> tuple[bytes, dict]:
        """The TRUS frame (PNG bytes) of plane z (mm; None: the acquired plane behind the tip) for the last
        move's tissue, and its facts (plane, seq, milliseconds, digest)."""
        if self.synth is None:
            raise ConfigError(
                f"{self.bundle.path}: the bundle has no image series or voxel tags: no TRUS frames",
                hint="build it from a patient directory with an image series",
            )
        frame = self._frame  # the last move's (a tuple replaced whole: no lock needed to read it)
        synth = self.synth
        if z is not None and not math.isfinite(z):
            raise ConfigError(f"TRUS plane z {z!r} is not a number", hint="give z in mm (scene frame)")
        with self._trus_lock:
            t0 = time.perf_counter()
            if frame is None:
                plane = float(np.median(synth.slice_z)) if z is None else float(z)
                img = synth.image(plane)
                seq = 0
            else:
                seq, corners, nominal, knots, tip = frame
                recover = self.bundle.edge_recovery()  # a 10-node model's edge nodes (one sparse solve)
                disp = corners if recover is None else recover(corners)
                plane = synth.plane_behind(float(tip[2])) if z is None else float(z)
                img = synth.image(plane, disp, needle=knots, needle_diameter=self.sim.needle.diameter, nominal=nominal)
            data = png_gray(img)
            ms = 1e3 * (time.perf_counter() - t0)
        return data, {"z": plane, "seq": seq, "ms": ms, "digest": hashlib.sha1(data).hexdigest()[:16]}


def _handler(session: ViewSession):
    class Handler(BaseHTTPRequestHandler):
        server_version = "brachyprep-view"
        protocol_version = "HTTP/1.1"  # keep-alive: the page's requests reuse one connection
        # headers and body go out as two writes: with Nagle's algorithm the second waits for the client's
        # delayed ACK (~40 ms a request, measured: 9 ms answers took 56 ms in the page)
        disable_nagle_algorithm = True

        def log_message(self, fmt, *args):  # the standard library writes every request to stderr
            log.debug("view: " + fmt, *args)

        def _send(self, code: int, body: bytes, ctype: str, headers: dict | None = None) -> None:
            self.send_response(code)
            self.send_header("Content-Type", ctype)
            self.send_header("Content-Length", str(len(body)))
            self.send_header("Cache-Control", "no-store")
            for k, v in (headers or {}).items():
                self.send_header(k, v)
            self.end_headers()
            self.wfile.write(body)

        def _json(self, obj, code: int = 200) -> None:
            self._send(code, json.dumps(obj, separators=(",", ":")).encode(), "application/json")

        def do_GET(self):  # noqa: N802 - the standard library's name
            t0 = time.perf_counter()
            try:
                self._get()
            finally:
                log.debug("view: %s answered in %.1f ms", self.path.split("?")[0], 1e3 * (time.perf_counter() - t0))

        def _get(self) -> None:
            url = urlparse(self.path)
            q = {k: v[-1] for k, v in parse_qs(url.query).items()}
            try:
                if url.path in ("/", "/index.html"):
                    self._static("index.html")
                elif url.path.startswith("/static/"):
                    self._static(url.path[len("/static/") :])
                elif url.path == "/favicon.ico":
                    self._send(204, b"", "image/x-icon")
                elif url.path == "/api/scene":
                    self._json(session.scene())
                elif url.path == "/api/status":
                    self._json(session.status())
                elif url.path == "/api/maxdepth":
                    self._json({"hole": q.get("hole"), "max_depth": session.max_depth(q.get("hole", ""))})
                elif url.path == "/api/move":
                    restart = q.get("restart", "0") == "1"
                    since = (int(q["epoch"]), int(q["since"])) if "since" in q and "epoch" in q else None
                    depth = float(q.get("depth", "nan"))
                    self._json(session.move(q.get("hole", ""), depth, restart=restart, since=since))
                elif url.path == "/api/trus.png":
                    z = float(q["z"]) if q.get("z") not in (None, "") else None
                    data, facts = session.trus(z)
                    self._send(
                        200,
                        data,
                        "image/png",
                        {
                            "X-Trus-Z": f"{facts['z']:.3f}",
                            "X-Trus-Seq": str(facts["seq"]),
                            "X-Trus-Ms": f"{facts['ms']:.2f}",
                            "X-Trus-Digest": facts["digest"],
                        },
                    )
                else:
                    self._json({"error": f"no such page: {url.path}"}, 404)
            except (BrachyprepError, ValueError) as exc:
                self._json({"error": str(exc)}, 400)
            except (BrokenPipeError, ConnectionResetError):  # the page went away mid-answer
                pass

        def _static(self, name: str) -> None:
            if name not in STATIC:  # a fixed list: no path from the URL reaches the file system
                self._json({"error": f"no such file: {name}"}, 404)
                return
            self._send(200, (VIEWER_DIR / name).read_bytes(), STATIC[name])

    return Handler


def make_server(session: ViewSession, port: int = 0) -> ThreadingHTTPServer:
    """A threading HTTP server for ``session`` on 127.0.0.1:port (0: a free port)."""
    if not 0 <= port <= 65535:
        raise ConfigError(f"--port {port} is not a TCP port", hint="give 1-65535, or 0 for a free port")
    try:
        server = ThreadingHTTPServer(("127.0.0.1", port), _handler(session))
    except OSError as exc:
        raise ConfigError(
            f"cannot listen on 127.0.0.1:{port} ({exc.strerror or exc})",
            hint="choose another --port, or --port 0 for a free one",
        ) from None
    server.daemon_threads = True
    return server


def run(args: argparse.Namespace) -> int:
    from brachyprep.runtime.bundle import bundle_path, open_bundle

    path = bundle_path(args.bundle)
    run_info = read_run(args.run_dir) if args.run_dir is not None else None
    bundle = open_bundle(path)
    with bundle:
        session = ViewSession(bundle, run=run_info, needle=args.needle, contact=args.contact)
        if run_info is not None:
            session.max_depth(run_info["hole"])  # a run through a hole this bundle lacks: refused now
        server = make_server(session, args.port)
        threading.Thread(target=session.warm, name="trus-warm", daemon=True).start()
        url = f"http://127.0.0.1:{server.server_address[1]}/"
        if args.json:
            print(json.dumps({"url": url, "bundle": str(path)}), flush=True)
        else:
            print(f"brachyprep view: {path.name} at {url} (Ctrl-C to stop)", flush=True)
        if not args.no_browser:
            import webbrowser

            webbrowser.open(url)
        try:
            server.serve_forever(poll_interval=0.2)
        finally:
            server.server_close()
            session.close()
    return 0
