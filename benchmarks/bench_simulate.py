"""One simulation step (the haptic loop) on bundles of growing size, vs rebuilding KW every step.

    python benchmarks/bench_simulate.py [--steps 1000] [--quick]

Bundles: the sample patient at its default element sizes (679 nodes) and two finer meshes of it
(prostate 4 mm; box 7 mm and 6.3 mm: 897 and 1,585 nodes), built into a temporary folder.
For each bundle and needle (rigid, flexible) the needle goes through template hole D4 to 60 mm at
0.25 mm per step (timing every step), then holds there jittering +-0.05 mm along the shaft for
``--steps`` steps (direction reversals: stick/slip switches).  The flexible needle's contact frames
turn a little every step, so its KW is rebuilt in the local frames every step anyway.  Baseline in the
same run: the same
held steps with KW rebuilt from the compliance every step (what a solver without the rank-one
switch and frame caching does).  Also reported: working nodes, and the node-relocation error
(how far contact nodes' rest positions were moved; compare with the element size).  Then contact
addition: footprint contact points on the default bundle (no node moves: the relocation column is the
no-force-jump residual), and, on a tet4 build of the sample (exact remeshing updates linear tets), node
addition by relocation vs exact remeshing (thesis 2.6: K updated with the moved elements and
refactorised): the cost of a step that adds a contact, and how far the base force of the two node
schemes differs along the insertion (the relocation approximation's error).

Device loop (issue 24): as a haptic device drives it, 1 kHz at 20 mm/s (0.02 mm a step), D4 in to
60 mm and back out (6,000 steps, first contact and every addition and release included), each step
timed: p50 / p95 / p99 / max and a histogram, for the needle prepared (``Simulator.prepare``: the K^-1
rows around the path read and its footprints precomputed before the loop) and, as the baseline in the
same run, not prepared (the rows read at first contact, every footprint integrated in the loop); on the
sample, its finer mesh and a ~5,000-node bundle (the box meshed at 5.8 mm throughout).  The
machine's noise beside it: a fixed numpy kernel (a 48 x 48 solve, about the working system's size)
timed after every step, whose own p99 and max say how much of a step's tail is the machine's.  One
BLAS thread, as :mod:`brachyprep.runtime.device` runs; the garbage collector left on (the device loop
turns it off).
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from brachyprep.benchmarks.common import machine_info, table

#: (label, prostate element size, box element size, box far element size) in mm; None keeps the sample's.
MESHES = [("default", None, None, None), ("fine", 4.0, 7.0, None), ("finer", 4.0, 6.3, None)]
#: The device loop's bundles: the sample, its finer mesh, and a ~5,000-node one (the box meshed at 5.8 mm
#: throughout, not graded to 40 mm: 4,997 nodes; 6 mm gave 4,592; a few minutes of K^-1).
LOOP_MESHES = [MESHES[0], MESHES[2], ("5k", 4.0, 5.8, 5.8)]


def _bundle(tmp: Path, label: str, prostate: float | None, box: float | None, far: float | None = None) -> Path:
    from brachyprep.pipeline.engine.build import build
    from brachyprep.samples.generate import sample_dir

    out = tmp / label
    if (out / "bundle.vtkhdf").exists():
        return out / "bundle.vtkhdf"
    scene = None
    if prostate is not None:
        text = (sample_dir() / "scene.toml").read_text()
        text = text.replace("element_size = 7.0 ", f"element_size = {prostate} ").replace(
            "element_size = 14.0 ", f"element_size = {box} "
        )
        if far is not None:
            text = text.replace("far_element_size = 40.0 ", f"far_element_size = {far} ")
        scene = tmp / f"{label}.toml"
        scene.write_text(text)
    build(sample_dir(), scene_file=scene, outdir=out)
    return out / "bundle.vtkhdf"


def _held(sim, steps: int, rebuild: bool) -> tuple[list[float], int]:
    base, R = sim.pose("D4", 60.0)
    times, switches = [], 0
    for i in range(steps):
        b = base.copy()
        b[2] += 0.05 * np.sin(2 * np.pi * i / 40)
        if rebuild:
            sim.ws = None  # baseline: KW rebuilt from C (and the frames) every step
        t0 = time.perf_counter()
        r = sim.step(b, R)
        times.append(time.perf_counter() - t0)
        switches += r.switches
    return times, switches


#: Histogram bins of the device loop's step times, ms.
BINS_MS = (0.0, 0.25, 0.5, 1.0, 2.0, 5.0, float("inf"))


def _device_loop(sim, hole: str, step_mm: float, depth: float, prepared: bool) -> dict:
    """Steps in to ``depth`` and out again at ``step_mm`` a step, timing each and the noise kernel after it."""
    rng = np.random.default_rng(0)
    A = rng.standard_normal((48, 48)) + 48 * np.eye(48)
    bvec = rng.standard_normal(48)
    from threadpoolctl import threadpool_limits

    limits = threadpool_limits(limits=1)  # as the device loop runs (runtime/device.py says why)
    prep = sim.prepare(hole) if prepared else 0.0
    n = int(round(depth / step_mm))
    depths = np.concatenate([np.arange(1, n + 1), np.arange(n - 1, -1, -1)]) * step_mm
    steps, kernel = np.empty(len(depths)), np.empty(len(depths))
    for i, d in enumerate(depths):
        base, R = sim.pose(hole, float(d))
        t0 = time.perf_counter()
        sim.step(base, R)
        t1 = time.perf_counter()
        np.linalg.solve(A, bvec)
        t2 = time.perf_counter()
        steps[i], kernel[i] = t1 - t0, t2 - t1
    limits.restore_original_limits()
    return {"prepare_s": prep, "steps_ms": steps * 1e3, "kernel_ms": kernel * 1e3}


def _loop_row(label: str, needle: str, r: dict) -> list:
    t, k = r["steps_ms"], r["kernel_ms"]
    hist = np.histogram(t, bins=BINS_MS)[0]
    return [
        label,
        needle,
        f"{r['prepare_s']:.2f}",
        len(t),
        float(np.median(t)),
        float(np.percentile(t, 95)),
        float(np.percentile(t, 99)),
        float(t.max()),
        int((t > 1.0).sum()),
        int((t > 2.0).sum()),
        " / ".join(str(int(h)) for h in hist),
        f"{np.median(k) * 1e3:.0f} / {np.percentile(k, 99) * 1e3:.0f} / {k.max() * 1e3:.0f}",
    ]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=1000)
    ap.add_argument("--quick", action="store_true", help="only the default bundle")
    ap.add_argument("--loop-only", action="store_true", help="only the device loop")
    args = ap.parse_args(argv)
    from brachyprep.runtime.bundle import open_bundle
    from brachyprep.runtime.simulate import Simulator

    print(machine_info())
    rows = []
    with tempfile.TemporaryDirectory() as td:
        loop_rows = []
        for label, pr, bx, far in MESHES[:1] if args.quick else LOOP_MESHES:
            path = _bundle(Path(td), label, pr, bx, far)
            with open_bundle(path) as b:
                for needle in ("rigid", "flexible"):
                    for prepared in (False, True):
                        r = _device_loop(Simulator(b, needle=needle), "D4", 0.02, 60.0, prepared)
                        name = f"{len(b.points)} nodes, " + ("prepared" if prepared else "not prepared (before)")
                        loop_rows.append(_loop_row(name, needle, r))
        print(
            "Device loop: D4 in to 60 mm and out at 0.02 mm a step (1 kHz at 20 mm/s), every step timed; "
            "histogram bins (ms): " + ", ".join(f"{a:g}-{b:g}" for a, b in zip(BINS_MS[:-1], BINS_MS[1:], strict=True))
        )
        print(
            table(
                [
                    "bundle",
                    "needle",
                    "prepare s",
                    "steps",
                    "step ms p50",
                    "p95",
                    "p99",
                    "max",
                    "> 1 ms",
                    "> 2 ms",
                    "histogram",
                    "noise kernel us p50 / p99 / max",
                ],
                loop_rows,
            )
        )
        print()
        if args.loop_only:
            return 0
        for label, pr, bx, far in MESHES[:1] if args.quick else MESHES:
            path = _bundle(Path(td), label, pr, bx, far)
            with open_bundle(path) as b:
                n = len(b.points)
                for needle in ("rigid", "flexible"):
                    sim = Simulator(b, needle=needle)
                    ins = []
                    for d in np.arange(1, 241) * 0.25:
                        base, R = sim.pose("D4", float(d))
                        t0 = time.perf_counter()
                        r = sim.step(base, R)
                        ins.append(time.perf_counter() - t0)
                    held, switches = _held(sim, args.steps, rebuild=False)
                    base_t, _ = _held(sim, args.steps, rebuild=True)
                    reloc = max(c.relocation for c in sim.contacts)
                    rows.append(
                        [
                            n,
                            needle,
                            len(sim.contacts),
                            statistics.median(ins) * 1e3,
                            max(ins) * 1e3,
                            statistics.median(held) * 1e3,
                            float(np.percentile(held, 95)) * 1e3,
                            statistics.median(base_t) * 1e3,
                            statistics.median(base_t) / statistics.median(held),
                            switches,
                            reloc,
                            r.axial_force,
                        ]
                    )
            # contact addition: footprint points (default bundle); node relocation (K unchanged) vs exact
            # remeshing (K updated and refactorised), which needs linear tets: on a tet4 build of the sample
            rrows = []
            tet4 = Path(td) / "default-tet4"
            from brachyprep.pipeline.engine.build import build
            from brachyprep.samples.generate import sample_dir

            build(sample_dir(), outdir=tet4, scene_overrides={"kinv": {"element": "tet4"}})
            runs = {}
            for mode, path in (
                ("footprint", Path(td) / "default" / "bundle.vtkhdf"),
                ("relocate", tet4 / "bundle.vtkhdf"),
                ("exact", tet4 / "bundle.vtkhdf"),
            ):
                with open_bundle(path) as b:
                    sim = Simulator(b) if mode == "footprint" else Simulator(b, remesh=mode, contact="node")
                    add_t, F = [], []
                    for d in np.arange(1, 241) * 0.25:
                        base, R = sim.pose("D4", float(d))
                        t0 = time.perf_counter()
                        r = sim.step(base, R)
                        dt = time.perf_counter() - t0
                        F.append(r.axial_force)
                        if any(e.startswith("added") for e in r.events):
                            add_t.append(dt)
                    runs[mode] = np.array(F)
                    moved = [c for c in sim.contacts if c.remeshed]
                    rrows.append(
                        [
                            f"footprint points, {b.element}" if mode == "footprint" else f"node, {mode}, {b.element}",
                            len(add_t),
                            statistics.median(add_t) * 1e3,
                            max(add_t) * 1e3,
                            len(moved),
                            max(c.relocation for c in sim.contacts),
                            F[-1],
                        ]
                    )
            dF = np.abs(runs["relocate"] - runs["exact"])
            rrows.append(
                [
                    "|relocate - exact| (N)",
                    "",
                    "",
                    "",
                    "",
                    f"mean {dF.mean():.3g}, median {np.median(dF):.3g}",
                    f"max {dF.max():.3g}",
                ]
            )
    print(
        table(
            [
                "nodes",
                "needle",
                "working nodes",
                "insert step ms (median)",
                "insert step ms (max)",
                "held step ms (median)",
                "held step ms (p95)",
                "rebuild-KW step ms (median)",
                "x faster",
                "switches",
                "max relocation mm",
                "axial force at 60 mm N",
            ],
            rows,
        )
    )
    print()
    print(
        "Contact addition on the default bundle, flexible needle, D4 to 60 mm at 0.25 mm/step (relocation: the "
        "node's move, or a footprint point's no-force-jump residual):"
    )
    print(
        table(
            [
                "contact",
                "contacts added",
                "adding step ms (median)",
                "adding step ms (max)",
                "nodes moved in the mesh",
                "max relocation error mm",
                "axial force at 60 mm N",
            ],
            rrows,
        )
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
