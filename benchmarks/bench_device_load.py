"""The 1 kHz device loop beside busy processes, with the normal scheduler and with SCHED_FIFO.

    python -m brachyprep.benchmarks.bench_device_load [--busy 0 1 2]

The sample's bundle (built into a temporary folder), the flexible needle through D4 to 60 mm and back
at 20 mm/s (6,000 steps at 1 kHz), prepared, as :func:`brachyprep.runtime.device.run_loop` drives it:
once on the normal scheduler and once with the servo thread under SCHED_FIFO (``realtime=True``; it
needs CAP_SYS_NICE or an RLIMIT_RTPRIO, and the row says what the thread got), with 0, 1 and 2
competing CPU-bound processes (a Python spin loop each; the machine has 2 cores).  Reported per run:
the step's p50 / p99 / max (ms, the simulator's own time), the ticks missed (a step that ended after
the next tick's start: the device's view, which the scheduler's delays add to) and the worst tick
lateness.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from brachyprep.benchmarks.common import machine_info, table


def main(argv: list[str] | None = None) -> int:
    from brachyprep.pipeline.engine.build import build
    from brachyprep.runtime.device import FakeDevice, run_loop
    from brachyprep.runtime.simulate import Simulator
    from brachyprep.samples.generate import sample_dir

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--busy", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--depth", type=float, default=60.0)
    args = ap.parse_args(argv)
    print(machine_info())
    rows = []
    with tempfile.TemporaryDirectory() as td:
        bundle = build(sample_dir(), outdir=Path(td) / "sample").outdir / "bundle.vtkhdf"
        for busy in args.busy:
            procs = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(busy)]
            try:
                time.sleep(0.5 if procs else 0.0)
                for realtime in (False, True):
                    sim = Simulator(bundle, needle="flexible")
                    rep = run_loop(sim, FakeDevice(sim, "D4", args.depth, 20.0), realtime=realtime)
                    s = rep.summary()
                    rows.append(
                        [
                            busy,
                            rep.scheduling,
                            s["steps"],
                            s["step_ms_p50"],
                            s["step_ms_p99"],
                            s["step_ms_max"],
                            sum(1 for t in rep.step_ms if t > 2.0),
                            s["missed"],
                            s["tick_late_ms_max"],
                        ]
                    )
            finally:
                for p in procs:
                    p.kill()
                    p.wait()
    print(f"the sample, flexible needle, D4 to {args.depth:g} mm and back at 20 mm/s, 1 kHz, prepared")
    print(
        table(
            [
                "busy processes",
                "servo thread",
                "steps",
                "step ms p50",
                "p99",
                "max",
                "steps > 2 ms",
                "ticks missed",
                "worst tick late ms",
            ],
            rows,
        )
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
