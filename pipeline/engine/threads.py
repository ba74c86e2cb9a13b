"""How many stages and BLAS threads a build runs at once.

numpy's and scipy's OpenBLAS (and OpenMP, where a library brings it) each keep a pool of spinning
threads.  On an idle 2-core machine two BLAS threads gain little on our matrices; with one other busy
process on those cores they collapse (the sample's 4-node K^-1 took 7.4 s instead of 0.33 s, 22x, in
the measurement that opened issue 18).  So a build sizes the pools itself: one BLAS thread per stage
unless ``--blas-threads`` says otherwise (measured faster even on the idle machine:
:data:`DEFAULT_BLAS_THREADS`), and the cores go to stages that run at once (``--jobs``, default: the
cores this process may use; the 1-minute load average is recorded, not used: it also counts the
builds that just finished).
threadpoolctl sets the pools, which are per process, once around the whole schedule; ``build.json``
records what was chosen.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

__all__ = ["available_cores", "busy_cores", "ThreadPlan", "plan", "DEFAULT_BLAS_THREADS"]


def available_cores() -> int:
    """The cores this process may run on (its CPU affinity; ``os.cpu_count()`` where that is unknown)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


def busy_cores() -> int:
    """Cores other processes keep busy: the 1-minute load average, rounded (0 where unknown)."""
    try:
        return max(0, int(os.getloadavg()[0] + 0.5))
    except (AttributeError, OSError):
        return 0


@dataclass(frozen=True)
class ThreadPlan:
    """jobs : stages at once; blas : BLAS/OpenMP threads each; and what they were sized from."""

    jobs: int
    blas: int
    cores: int
    busy: int
    source: str

    def record(self) -> dict:
        return {
            "jobs": self.jobs,
            "blas_threads": self.blas,
            "cores": self.cores,
            "busy_cores": self.busy,
            "by": self.source,
        }

    def limits(self):
        """A context in which the BLAS and OpenMP pools hold ``blas`` threads (threadpoolctl)."""
        from threadpoolctl import threadpool_limits

        return threadpool_limits(limits=self.blas)


#: BLAS threads per stage unless asked: one.  Measured (benchmarks/results_scale.md): the sample's kinv
#: stage took 3.8 s with one BLAS thread and 4.81 s with two on the idle 2-core machine, 4.1 s and
#: 5.98 s beside one busy process; its panel products are many small matrix products, which a second
#: thread slows.  The cores go to stages running at once instead (``jobs``).
DEFAULT_BLAS_THREADS = 1


def plan(jobs: int | None = None, blas: int | None = None) -> ThreadPlan:
    """Stages at once and BLAS threads per stage.  ``jobs`` None: the cores this process may use (not
    fewer for a busy machine: the load average also counts the builds that just finished, and one BLAS
    thread per stage does not spin); ``blas`` None: :data:`DEFAULT_BLAS_THREADS`.  The busy cores are
    recorded only."""
    cores, busy = available_cores(), busy_cores()
    j = max(1, int(jobs)) if jobs is not None else cores
    b = max(1, int(blas)) if blas is not None else DEFAULT_BLAS_THREADS
    source = "given" if blas is not None else "default"
    return ThreadPlan(j, b, cores, busy, source)
