"""TRUS synthesis of a deformed plane: speed and error of the inverted approach and its options vs the direct one.

    python benchmarks/bench_trus.py [--repeats 15]

The sample bundle, the flexible needle inserted through D4 to 40 mm; the plane of slice 5 (z = 25
mm, the needle crosses it), 640 x 480 pixels.  Reference: the inverted map computed in float64
with linear interpolation.  Rows: the inverted approach (Alg. 4.3 with tag starts and face walks)
with nearest / linear / cubic interpolation, 1 or 2 threads, map stride 1 or 2; the direct
approach (4.4: tagged voxels moved forward and splatted); and the thesis's Alg. 4.3 as written
(every element tested for every pixel), timed on 500 pixels and scaled to the image.
Errors: the nominal-position error of the map (mm; max and mean over the pixels), and the mean
and 99th-percentile absolute grey-level difference from the reference image.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np

from brachyprep.benchmarks.common import machine_info, table


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=15)
    args = ap.parse_args(argv)
    from brachyprep.pipeline.engine.build import build
    from brachyprep.runtime.bundle import open_bundle
    from brachyprep.runtime.simulate import Simulator
    from brachyprep.runtime.trus import TrusSynthesizer
    from brachyprep.samples.generate import sample_dir

    print(machine_info())
    with tempfile.TemporaryDirectory() as td:
        build(sample_dir(), outdir=Path(td))
        with open_bundle(Path(td) / "bundle.vtkhdf") as b:
            sim = Simulator(b)
            r = list(sim.insert("D4", 40.0, 0.5))[-1]
            u = sim.displacements()
            z = float(b.read("/images/slice_z")[5])
            one, two = TrusSynthesizer(b, threads=1), TrusSynthesizer(b, threads=2)
            X_ref, _ = one.nominal_positions(z, u, dtype=np.float64)
            ref = one.sample(X_ref, "linear")
            rows = []
            X32, _ = one.nominal_positions(z, u)
            X2, _ = one.nominal_positions(z, u, stride=2)
            for order in ("nearest", "linear", "cubic"):
                one.image(z, u, order=order)  # warm the caches (cubic: the spline coefficients)
            cases = [
                ("inverted, nearest, 1 thread", lambda: one.image(z, u, order="nearest"), X32),
                ("inverted, linear, 1 thread", lambda: one.image(z, u), X32),
                ("inverted, cubic, 1 thread", lambda: one.image(z, u, order="cubic"), X32),
                ("inverted, linear, 2 threads", lambda: two.image(z, u), X32),
                ("inverted, linear, 2 threads, map stride 2", lambda: two.image(z, u, map_stride=2), X2),
                ("inverted, linear, 2 threads, with needle overlay", lambda: two.image(z, u, needle=r.knots), None),
                ("direct (4.4), 1 thread", lambda: one.direct_image(z, u), None),
            ]
            # round-robin repeats: a noisy spell of the machine slows every method alike
            times = {name: [] for name, _, _ in cases}
            images = {}
            for _ in range(args.repeats):
                for name, fn, _ in cases:
                    t0 = time.perf_counter()
                    images[name] = fn()
                    times[name].append(time.perf_counter() - t0)
            for name, _, X in cases:
                t = float(np.median(times[name]))
                d = np.abs(np.asarray(images[name], float) - ref)
                mx = me = float("nan")
                if X is not None:
                    e = np.linalg.norm(np.asarray(X, float) - X_ref, axis=-1)
                    mx, me = float(e.max()), float(e.mean())
                rows.append([name, t * 1e3, 1.0 / t, mx, me, float(d.mean()), float(np.percentile(d, 99))])
            # Alg. 4.3 as written: every element for every pixel, on a sample of pixels
            pd = (b.points + u)[b.tets]
            Jinv = np.linalg.inv(np.stack([pd[:, 1] - pd[:, 0], pd[:, 2] - pd[:, 0], pd[:, 3] - pd[:, 0]], axis=2))
            X, Y = one.pixel_xy(5)
            rng = np.random.default_rng(0)
            pick = rng.integers(0, X.size, 500)
            t0 = time.perf_counter()
            for p in pick:
                x = np.array([X.flat[p], Y.flat[p], z])
                lam = np.einsum("kij,kj->ki", Jinv, x - pd[:, 0])
                np.argmax(np.minimum(1 - lam.sum(1), lam.min(1)))
            t_brute = (time.perf_counter() - t0) / len(pick) * X.size
            rows.append(
                [
                    "Alg. 4.3 as written (every element per pixel), scaled from 500 pixels",
                    t_brute * 1e3,
                    1.0 / t_brute,
                    0.0,
                    0.0,
                    0.0,
                    0.0,
                ]
            )
            one.close()
            two.close()
    print(f"deformation: max |u| = {np.abs(u).max():.3f} mm, {len(sim.contacts)} contact nodes")
    print(
        table(
            [
                "method",
                "ms per frame (median)",
                "frames/s",
                "map error max mm",
                "map error mean mm",
                "grey error mean",
                "grey error p99",
            ],
            rows,
        )
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
