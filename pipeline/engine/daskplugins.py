"""Dask plugins of :mod:`brachyprep.pipeline.engine.cohort` (imported only where Dask runs the cohort)."""

from __future__ import annotations

from distributed.diagnostics.plugin import WorkerPlugin

from brachyprep.pipeline.engine.fsutil import exit_with_parent

__all__ = ["ExitWithParent"]

#: seconds between a worker's looks at its parent process
PARENT_POLL_S = 1.0


class ExitWithParent(WorkerPlugin):
    """A LocalCluster worker ends when the process that started it (the ``build-many`` running the cohort,
    whose nanny spawned it) is gone.  Its workers are not daemonic (the mesher forks gmsh's child), so
    nothing else ends them: a ``build-many`` killed with SIGKILL left two workers building on."""

    name = "brachyprep-exit-with-parent"

    def setup(self, worker) -> None:
        exit_with_parent(PARENT_POLL_S)
