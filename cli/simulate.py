"""``brachyprep simulate BUNDLE --hole D4 --depth 60 -o RUN_DIR``: a straight needle insertion.

Writes into RUN_DIR (built in a temporary folder beside it and renamed when complete, so a failed
run leaves no half-written folder):

* ``forces.csv``: one row per step: depth, tip, base force and torque (scene frame), the axial
  resistance, contact counts, stick/slip switches, node-relocation error, events;
* ``force_vs_depth.png``: axial base force against insertion depth, with the events marked;
* ``trus/frame_NNNN.png`` every ``--trus-every`` steps: the synthesised TRUS image of the plane
  at or just behind the needle tip (or ``--probe-z``, or swept along z: ``--probe-sweep``), the needle overlaid;
* ``run.json``: the arguments, the bundle's build key, timings (median step; median and slowest TRUS
  frame; ``trus_warm_s``, what the frames need made before the loop: the planes' tables, the K^-1
  block read, a 10-node model's edge recovery) and every event.
"""

from __future__ import annotations

import argparse
import csv
import io
import json
import logging
import math
import os
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from brachyprep.pipeline.engine.fsutil import ensure_writable, output_error
from brachyprep.runtime.errors import ConfigError, OutputError

log = logging.getLogger(__name__)

CSV_COLUMNS = [
    "step",
    "depth_mm",
    "tip_x_mm",
    "tip_y_mm",
    "tip_z_mm",
    "force_x_N",
    "force_y_N",
    "force_z_N",
    "torque_x_Nmm",
    "torque_y_Nmm",
    "torque_z_Nmm",
    "axial_force_N",
    "contacts",
    "stuck",
    "switches",
    "relocation_mm",
    "footprint_lost",
    "events",
]


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("bundle", type=Path, help="a bundle file (bundle.vtkhdf) or a build output folder holding one")
    p.add_argument("--hole", required=True, help="template hole, named as on the clinical template (e.g. D4, c3.5)")
    p.add_argument("--depth", type=float, required=True, help="final tip depth past the tissue's entry face, mm")
    p.add_argument("--speed", type=float, default=0.25, help="insertion per step, mm (default 0.25)")
    p.add_argument("--trus-every", type=int, default=0, metavar="N", help="write a TRUS frame every N steps (0: none)")
    p.add_argument(
        "--probe-z",
        type=float,
        default=None,
        help="TRUS plane z (mm, scene frame); default: the acquired slice at or just behind the tip",
    )
    p.add_argument(
        "--probe-sweep",
        type=float,
        default=None,
        metavar="MM",
        help="sweep the TRUS plane MM per frame from the first acquired slice to the last and back, as a "
        "stepper moves the probe (instead of following the tip or --probe-z)",
    )
    p.add_argument(
        "--interpolation", choices=["nearest", "linear", "cubic"], default="linear", help="TRUS slice interpolation"
    )
    p.add_argument(
        "--needle", choices=["flexible", "rigid"], default="flexible", help="needle model (default flexible)"
    )
    p.add_argument(
        "--contact",
        choices=["footprint", "node"],
        default=None,
        help="footprint (default): contact points whose forces spread over a Gaussian footprint, independent of "
        "the mesh; node: each force on one mesh node (the thesis's; default with --remesh exact)",
    )
    p.add_argument("--footprint", type=float, default=None, metavar="MM", help="footprint width (Gaussian sigma, mm)")
    p.add_argument(
        "--remesh",
        choices=["relocate", "exact"],
        default="relocate",
        help="with --contact node, how a node joins the needle: relocate its rest position (fast, default) or move "
        "it in the mesh and update K (exact)",
    )
    p.add_argument(
        "-o", "--out", type=Path, default=None, help="run folder (default ./brachyprep-run/<hole>-<depth>mm)"
    )
    p.add_argument("--force", action="store_true", help="replace the run folder if it exists")


class _Sweep:
    """The plane of a probe swept along z by its stepper: ``step`` mm a frame from ``lo`` to ``hi`` and
    back (mm, scene frame), reflected at the ends."""

    def __init__(self, lo: float, hi: float, step: float):
        self.lo, self.hi, self.step = lo, hi, step
        self.z, self.sign = lo, 1.0

    def next(self) -> float:
        z = self.z
        if self.hi > self.lo:
            nxt = self.z + self.sign * self.step
            while not self.lo <= nxt <= self.hi:  # reflect (a step longer than the range bounces again)
                if nxt > self.hi:
                    nxt, self.sign = 2 * self.hi - nxt, -1.0
                else:
                    nxt, self.sign = 2 * self.lo - nxt, 1.0
            self.z = nxt
        return z


def _png(path: Path, img: np.ndarray) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.image as mpimg

    mpimg.imsave(path, img, cmap="gray", vmin=0, vmax=255)


def _plot(path: Path, rows: list[dict], hole: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    d = np.array([r["depth_mm"] for r in rows])
    f = np.array([r["axial_force_N"] for r in rows])
    fig, ax = plt.subplots(figsize=(7, 4), dpi=100)
    ax.plot(d, f, lw=1.2, color="C0")
    for r in rows:
        for ev in r["events"].split("; "):
            if ev.startswith("punctured"):
                ax.axvline(r["depth_mm"], color="C3", lw=0.8, ls="--")
                ax.annotate(
                    ev.split(" at ")[0], (r["depth_mm"], f.max()), rotation=90, fontsize=7, va="top", ha="right"
                )
    ax.set_xlabel("insertion depth past the entry face (mm)")
    ax.set_ylabel("axial force at the needle base (N)")
    ax.set_title(f"needle insertion through {hole}")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def run(args: argparse.Namespace) -> int:
    from brachyprep.runtime.bundle import bundle_path, open_bundle
    from brachyprep.runtime.simulate import Simulator

    if args.depth <= 0:
        raise ConfigError(f"--depth must be > 0 mm (got {args.depth})")
    if args.speed <= 0:
        raise ConfigError(f"--speed must be > 0 mm per step (got {args.speed})")
    if args.trus_every < 0:
        raise ConfigError(f"--trus-every must be >= 0 (got {args.trus_every})")
    if args.probe_sweep is not None and args.probe_z is not None:
        raise ConfigError("--probe-sweep and --probe-z both place the TRUS plane", hint="pass one of them")
    if args.probe_sweep is not None and not (math.isfinite(args.probe_sweep) and args.probe_sweep > 0):
        raise ConfigError(f"--probe-sweep must be a positive step in mm (got {args.probe_sweep:g})")
    path = bundle_path(args.bundle)
    out = args.out or Path("brachyprep-run") / f"{args.hole}-{args.depth:g}mm"
    out = out.resolve()
    if out.exists() and (not out.is_dir() or any(out.iterdir())) and not args.force:
        raise OutputError(f"run folder {out} already exists", hint="pass --force to replace it, or choose another -o")
    ensure_writable(out.parent, "run folder")
    bundle = open_bundle(path)
    try:
        tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".tmp", dir=out.parent))
    except OSError as exc:
        bundle.close()
        raise output_error(exc, out.parent, "run folder") from None
    try:
        with bundle:
            contact = args.contact or ("node" if args.remesh == "exact" else "footprint")
            extra = {} if args.footprint is None else {"footprint_sigma": args.footprint}
            sim = Simulator(bundle, needle=args.needle, remesh=args.remesh, contact=contact, **extra)
            warnings = sim.check_path(args.hole, args.depth)  # a bad hole or depth fails before any work
            for w in warnings:
                log.warning("%s", w)
            synth = None
            trus_warm_s = 0.0
            trus_plane: str | None = None
            if args.trus_every:
                from brachyprep.runtime.trus import TrusSynthesizer

                synth = TrusSynthesizer(bundle)
                (tmp / "trus").mkdir()
                # the planes the run's frames will show, made before the loop: no frame stalls at a new plane
                if args.probe_z is not None:
                    planes, trus_plane = [args.probe_z], f"z = {args.probe_z:g} mm"
                elif args.probe_sweep is not None:
                    planes = list(synth.slice_z)  # the sweep passes them all
                    sweep = _Sweep(float(np.min(synth.slice_z)), float(np.max(synth.slice_z)), args.probe_sweep)
                    trus_plane = f"sweep, {args.probe_sweep:g} mm a frame"
                else:
                    tip_end = float(sim.box[0, 2]) + args.depth
                    planes = [z for z in synth.slice_z if z <= tip_end] or [synth.plane_behind(tip_end)]
                    trus_plane = "behind the tip"
                trus_warm_s = synth.warm(planes) + sim.keep_block()
            rows, events, step_s, trus_s = [], [], [], []
            t_prev = time.perf_counter()
            for i, r in enumerate(sim.insert(args.hole, args.depth, args.speed), start=1):
                step_s.append(time.perf_counter() - t_prev)
                rows.append(
                    {
                        "step": i,
                        "depth_mm": r.depth,
                        "tip_x_mm": r.tip[0],
                        "tip_y_mm": r.tip[1],
                        "tip_z_mm": r.tip[2],
                        "force_x_N": r.force[0],
                        "force_y_N": r.force[1],
                        "force_z_N": r.force[2],
                        "torque_x_Nmm": r.torque[0],
                        "torque_y_Nmm": r.torque[1],
                        "torque_z_Nmm": r.torque[2],
                        "axial_force_N": r.axial_force,
                        "contacts": len(r.nodes),
                        "stuck": int(r.stuck.sum()),
                        "switches": r.switches,
                        "relocation_mm": r.relocation,
                        "footprint_lost": r.footprint_lost,
                        "events": "; ".join(r.events),
                    }
                )
                events += [{"step": i, "depth_mm": r.depth, "event": e} for e in r.events]
                if synth is not None and i % args.trus_every == 0:
                    t0 = time.perf_counter()
                    if args.probe_z is not None:
                        z = args.probe_z
                    elif args.probe_sweep is not None:
                        z = sweep.next()
                    else:
                        z = synth.plane_behind(float(r.tip[2]))
                    img = synth.image(
                        z,
                        sim.displacements(),
                        order=args.interpolation,
                        needle=r.knots,
                        needle_diameter=sim.needle.diameter,
                        nominal=sim.nominal_points(),
                    )
                    trus_s.append(time.perf_counter() - t0)
                    _png(tmp / "trus" / f"frame_{i:04d}.png", img)
                t_prev = time.perf_counter()
            if synth is not None:
                synth.close()
            buf = io.StringIO()
            w = csv.DictWriter(buf, fieldnames=CSV_COLUMNS, lineterminator="\n")
            w.writeheader()
            for row in rows:
                w.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in row.items()})
            (tmp / "forces.csv").write_text(buf.getvalue(), encoding="utf-8")
            _plot(tmp / "force_vs_depth.png", rows, args.hole)
            peak = max(rows, key=lambda r: r["axial_force_N"])
            summary = {
                "bundle": str(path),
                "build_key": bundle.attrs().get("build_key"),
                "hole": args.hole,
                "depth_mm": args.depth,
                "speed_mm_per_step": args.speed,
                "needle": args.needle,
                "remesh": args.remesh,
                "contact": contact,
                "footprint_sigma_mm": sim.sigma if contact == "footprint" else None,
                "footprint_spacing_mm": sim.spacing if contact == "footprint" else None,
                "needle_model": {
                    "nodes": sim.needle.nodes,
                    "elements": sim.needle.elements,
                    "sections": sim.needle.sections,
                    "bending_scale": sim.needle.bending_scale,
                },
                "steps": len(rows),
                "peak_axial_force_N": peak["axial_force_N"],
                "peak_depth_mm": peak["depth_mm"],
                "final_contacts": rows[-1]["contacts"],
                "max_relocation_mm": max(r["relocation_mm"] for r in rows),
                "max_footprint_lost": max(r["footprint_lost"] for r in rows),
                "step_ms_median": 1e3 * float(np.median(step_s)),
                "trus_plane": trus_plane,
                "trus_frames": len(trus_s),
                "trus_ms_median": 1e3 * float(np.median(trus_s)) if trus_s else None,
                "trus_ms_max": 1e3 * float(np.max(trus_s)) if trus_s else None,
                "trus_warm_s": trus_warm_s if synth is not None else None,
                "events": events,
                "warnings": warnings,
            }
            (tmp / "run.json").write_text(json.dumps(summary, indent=1), encoding="utf-8")
        if out.exists():
            old = out.with_name(f".{out.name}.old.{os.getpid()}")
            out.rename(old)
            tmp.rename(out)
            shutil.rmtree(old, ignore_errors=True)
        else:
            tmp.rename(out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    if args.json:
        print(json.dumps({**summary, "out": str(out)}, indent=1))
    elif not args.quiet:
        print(
            f"{len(rows)} steps to {args.depth:g} mm through {args.hole}: peak axial force {peak['axial_force_N']:.3f} "
            f"N at {peak['depth_mm']:.2f} mm, {rows[-1]['contacts']} contact nodes, median step "
            f"{summary['step_ms_median']:.2f} ms"
            + (f", {len(trus_s)} TRUS frames ({summary['trus_ms_median']:.0f} ms each)" if trus_s else "")
            + f"; wrote {out}"
        )
    return 0
