"""Bundle write: size and time with and without compression, validation / open time, and what trusting it
costs (the checks at open and before use), on the sample.

    python benchmarks/bench_bundle.py [--repeats 3]

The sample is built once (all stages); the bundle is then written ``repeats``
times per compression setting from the same artifacts (median time).  gzip
(level ``tol.bundle_gzip_level``, with shuffle) is the baseline's alternative:
``none`` still chunks and fletcher32-checks the large datasets.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

from brachyprep.benchmarks.common import machine_info, median_time, table


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args(argv)
    from brachyprep.pipeline.engine.build import build
    from brachyprep.pipeline.engine.scene import load_scene
    from brachyprep.pipeline.stages.bundle import artifact_inputs, write_bundle
    from brachyprep.runtime.bundle import open_bundle, validate
    from brachyprep.samples.generate import sample_dir

    tmp = Path(tempfile.mkdtemp())
    r = build(sample_dir(), outdir=tmp / "build")
    a = r.artifacts
    scene = load_scene(sample_dir() / "scene.toml")
    print(machine_info())
    rows = []
    # the stored tag weights (format 1.x's layout; bundle.tag_weights = "stored") are the baseline
    for comp, weights in (("gzip", "stored"), ("none", "derived"), ("gzip", "derived")):
        path = tmp / f"{comp}-{weights}.vtkhdf"
        data = {**scene.data, "bundle": {**scene.data.get("bundle", {}), "tag_weights": weights}}

        def write():
            return write_bundle(
                path,
                **artifact_inputs(a),
                scene=data,
                scene_sha256=scene.digest,
                provenance={},
                compression=comp,
            )

        t, (_, sizes) = median_time(write, args.repeats)
        tv, res = median_time(lambda: validate(path), args.repeats)
        t0 = time.perf_counter()
        with open_bundle(path) as b:
            b.points, b.tets, b.read("/fem/kinv/nodes")
        t_open = time.perf_counter() - t0
        rows.append(
            [
                comp,
                weights,
                path.stat().st_size / 2**20,
                sizes.get("tags", 0.0),
                sizes.get("fem", 0.0),
                sizes.get("images", 0.0),
                t,
                tv,
                t_open,
                res.ok,
            ]
        )
    print(
        table(
            [
                "compression",
                "tag weights",
                "file MiB",
                "tags MiB",
                "fem MiB",
                "images MiB",
                "write s (median)",
                "validate s",
                "open + mesh s",
                "valid",
            ],
            rows,
        )
    )
    # what trusting the (gzip) bundle costs: each check on a fresh open (runtime/bundlecheck.py)
    path = tmp / "gzip-derived.vtkhdf"
    from brachyprep.pipeline.engine.fsutil import sha256_file

    def check(name: str):
        def run():
            with open_bundle(path) as b:
                if name:
                    b.dataset(name)

        return run

    t_open, _ = median_time(check(""), args.repeats)
    t_k, _ = median_time(check("/fem/kinv/block"), args.repeats)
    t_w, _ = median_time(check("/tags/element"), args.repeats)

    def derive():
        with open_bundle(path) as b:
            for s in range(len(b.read("/images/slice_z"))):
                b.tag_weights(s)

    t_d, _ = median_time(derive, args.repeats)
    t_sha, _ = median_time(lambda: sha256_file(path), args.repeats)
    with open_bundle(path) as b:
        k_mb = b.dataset("/fem/kinv/block").nbytes / 2**20
        w_mb = b.dataset("/tags/element").nbytes / 2**20
        n_slices = len(b.read("/images/slice_z"))
    print()
    print(
        table(
            ["check (gzip bundle, medians)", "seconds", "what"],
            [
                ["open_bundle: structure, attribute checksum, bounds", t_open, "every open"],
                ["+ K^-1 whole (SHA-256, finite, bounds)", t_k - t_open, f"{k_mb:.1f} MiB raw, before the first step"],
                ["+ tag elements whole", t_w - t_open, f"{w_mb:.1f} MiB raw, before the first TRUS frame"],
                [
                    "+ tag weights derived, every slice",
                    t_d - t_open,
                    f"{n_slices} slices; the runtime derives a slice's when its first frame needs it",
                ],
                ["validate (everything)", rows[-1][7], "brachyprep validate"],
                ["SHA-256 of the file (cached bundle intact)", t_sha, f"{path.stat().st_size / 2**20:.1f} MiB"],
            ],
        )
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
