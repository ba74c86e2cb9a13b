"""A haptic device loop around :meth:`Simulator.step <brachyprep.runtime.simulate.Simulator.step>`: a
fixed-rate servo thread (1 kHz by default) that reads the device's latest needle-base pose, steps the
simulation within the period and counts the deadlines it missed.

    python -m brachyprep.runtime.device BUNDLE [--hole D4] [--depth 60] [--speed 20] [--rate 1000]

The device here is a fake one (:class:`FakeDevice`: a straight insertion through a template hole and
back out at a constant speed, its pose a function of the time since it started, as an encoder would
report it); a real device's driver replaces its ``pose``.  What the loop does, and why:

* :meth:`~brachyprep.runtime.simulate.Simulator.prepare` first, outside the loop: the K^-1 rows around
  the path and its contact footprints are ready before the first contact.
* every step gets a budget (``budget`` of the period): work that can wait (the next contact point made
  ahead) is left to a later step rather than overrun the tick.
* one BLAS thread (threadpoolctl): the loop's matrices are tens of rows, where a second thread only
  adds synchronisation, and a stall whenever the other core is busy (measured on the sample's flexible
  needle: p99 1.8 ms with two OpenBLAS threads beside a busy core, 1.2 ms with one).
* the garbage collector is frozen and disabled while the loop runs (a full collection is a pause of
  milliseconds; the loop allocates little, and collection resumes after it).
* between ticks the thread sleeps to a little before the next tick and spins the rest (``sleep`` alone
  wakes up to ~0.1 ms late).
* ``realtime=True`` (``--realtime``) asks the kernel to run the servo thread under SCHED_FIFO, so that
  busy processes on its core wait for it instead of sharing the core with it; this needs
  CAP_SYS_NICE or an RLIMIT_RTPRIO (``ulimit -r``), and without them the loop runs on the normal
  scheduler and its report says so (``scheduling``).  ``benchmarks/bench_device_load.py`` measures both
  beside busy processes.

A tick is *missed* when its step ends after the tick's deadline (the start of the next tick); the next
tick then starts at once with the device's latest pose (no catching up with stale poses).
"""

from __future__ import annotations

import argparse
import gc
import os
import sys
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from brachyprep.runtime.errors import BrachyprepError
from brachyprep.runtime.simulate import Simulator

__all__ = ["FakeDevice", "LoopReport", "run_loop", "main"]

#: The servo thread sleeps until this long (s) before a tick, then spins (sleep wakes up late).
SPIN_S = 2e-4
#: SCHED_FIFO priority of the servo thread with ``realtime=True`` (1-99; above the kernel's default
#: threaded interrupt handlers' 50 would delay the device's own interrupts).
REALTIME_PRIORITY = 40


def _realtime(priority: int = REALTIME_PRIORITY) -> str:
    """Put the calling thread under SCHED_FIFO at ``priority``; returns the scheduling it runs under."""
    if not hasattr(os, "sched_setscheduler"):
        return "normal (this platform has no SCHED_FIFO)"
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))  # 0: the calling thread
    except OSError as exc:  # EPERM without CAP_SYS_NICE or an RLIMIT_RTPRIO
        return f"normal (SCHED_FIFO refused: {exc.strerror}; needs CAP_SYS_NICE or ulimit -r)"
    return f"SCHED_FIFO {priority}"


class FakeDevice:
    """A needle base moved straight through ``hole`` to ``depth`` mm past the entry face and back out, at
    ``speed`` mm/s, starting when :meth:`start` is called.  :meth:`pose` gives the pose now."""

    def __init__(self, sim: Simulator, hole: str, depth: float, speed: float):
        if not speed > 0 or not depth > 0:
            raise ValueError(f"speed and depth must be > 0 (got {speed} mm/s, {depth} mm)")
        self.sim, self.hole, self.depth, self.speed = sim, hole, float(depth), float(speed)
        self._t0: float | None = None

    @property
    def duration(self) -> float:
        """Seconds from start to the needle back at the entry face."""
        return 2.0 * self.depth / self.speed

    def start(self) -> None:
        self._t0 = time.perf_counter()

    def pose(self) -> tuple[np.ndarray, np.ndarray, float, bool]:
        """(base (3,) mm, rotation (3, 3), tip depth mm, done) at this moment."""
        if self._t0 is None:
            raise RuntimeError("FakeDevice.pose before start()")
        t = time.perf_counter() - self._t0
        travelled = self.speed * t
        d = travelled if travelled <= self.depth else max(2.0 * self.depth - travelled, 0.0)
        base, R = self.sim.pose(self.hole, d)
        return base, R, d, t >= self.duration


@dataclass
class LoopReport:
    """What a device loop did: ticks run and missed, step times (ms), the loop's rate (Hz) and the last
    step's axial force (N)."""

    rate: float
    prepare_s: float
    steps: int = 0
    missed: int = 0
    over_budget: int = 0
    step_ms: list = field(default_factory=list)
    contacts_max: int = 0
    axial_force_max: float = 0.0
    scheduling: str = "normal"  #: the servo thread's scheduler (``realtime``)
    tick_late_ms_max: float = 0.0  #: the latest a step started after its tick (ms): the scheduler's delay

    def summary(self) -> dict:
        t = np.asarray(self.step_ms) if self.step_ms else np.zeros(1)
        return {
            "rate_hz": self.rate,
            "prepare_s": round(self.prepare_s, 3),
            "steps": self.steps,
            "missed": self.missed,
            "over_budget": self.over_budget,
            "step_ms_p50": round(float(np.median(t)), 3),
            "step_ms_p99": round(float(np.percentile(t, 99)), 3),
            "step_ms_max": round(float(t.max()), 3),
            "tick_late_ms_max": round(self.tick_late_ms_max, 3),
            "scheduling": self.scheduling,
            "contacts_max": self.contacts_max,
            "axial_force_max_N": round(self.axial_force_max, 3),
        }


def _serve(
    sim: Simulator, device: FakeDevice, period: float, budget: float, report: LoopReport, realtime: bool
) -> None:
    if realtime:
        report.scheduling = _realtime()
    device.start()
    tick = time.perf_counter()
    while True:
        report.tick_late_ms_max = max(report.tick_late_ms_max, 1e3 * (time.perf_counter() - tick))
        base, R, depth, done = device.pose()
        r = sim.step(base, R, depth=depth, budget=budget)
        end = time.perf_counter()
        report.steps += 1
        report.step_ms.append(r.seconds * 1e3)
        report.over_budget += r.over_budget
        report.contacts_max = max(report.contacts_max, len(sim.contacts))
        report.axial_force_max = max(report.axial_force_max, r.axial_force)
        tick += period
        if end > tick:
            report.missed += 1
            tick = end  # start the next tick now, with the device's latest pose
        if done:
            return
        wait = tick - time.perf_counter()
        if wait > SPIN_S:
            time.sleep(wait - SPIN_S)
        while time.perf_counter() < tick:
            pass


def run_loop(
    sim: Simulator, device: FakeDevice, rate: float = 1000.0, budget: float = 0.8, realtime: bool = False
) -> LoopReport:
    """Drive ``sim`` from ``device`` at ``rate`` Hz in a servo thread until the device is done; each step
    gets ``budget`` of the period; ``realtime`` runs the servo thread under SCHED_FIFO where the process
    may (its report's ``scheduling`` says what it got).  Returns the :class:`LoopReport`."""
    if not rate > 0 or not 0 < budget <= 1:
        raise ValueError(f"rate must be > 0 Hz and budget in (0, 1] (got {rate}, {budget})")
    report = LoopReport(rate=float(rate), prepare_s=sim.prepare(device.hole))
    period = 1.0 / rate
    from threadpoolctl import threadpool_limits

    was_enabled = gc.isenabled()
    gc.collect()
    gc.freeze()
    gc.disable()
    try:
        with threadpool_limits(limits=1):
            th = threading.Thread(
                target=_serve, args=(sim, device, period, budget * period, report, realtime), daemon=True
            )
            th.start()
            th.join()
    finally:
        gc.unfreeze()
        if was_enabled:
            gc.enable()
    return report


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description="a 1 kHz device loop on a bundle, with a fake device")
    ap.add_argument("bundle")
    ap.add_argument("--hole", default="D4")
    ap.add_argument("--depth", type=float, default=60.0, help="mm past the entry face")
    ap.add_argument("--speed", type=float, default=20.0, help="mm/s")
    ap.add_argument("--rate", type=float, default=1000.0, help="Hz")
    ap.add_argument("--needle", default="flexible", choices=("flexible", "rigid"))
    ap.add_argument("--realtime", action="store_true", help="run the servo thread under SCHED_FIFO (if permitted)")
    args = ap.parse_args(argv)
    try:
        sim = Simulator(args.bundle, needle=args.needle)
        sim.check_path(args.hole, args.depth)
        report = run_loop(
            sim, FakeDevice(sim, args.hole, args.depth, args.speed), rate=args.rate, realtime=args.realtime
        )
    except (BrachyprepError, ValueError) as exc:  # bad input: one line, exit 2 (as the brachyprep CLI)
        print(f"brachyprep.runtime.device: error: {exc}", file=sys.stderr)  # noqa: T201
        return 2
    for k, v in report.summary().items():
        print(f"{k}: {v}")  # noqa: T201 - the example's output
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
