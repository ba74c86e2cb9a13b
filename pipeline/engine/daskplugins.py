"""Dask plugins of :mod:`brachyprep.pipeline.engine.cohort` (imported only where Dask runs the cohort)."""

from __future__ import annotations

import os
import threading
import time

from distributed.diagnostics.plugin import WorkerPlugin

__all__ = ["ExitWithParent"]

#: seconds between a worker's looks at its parent process
PARENT_POLL_S = 1.0


class ExitWithParent(WorkerPlugin):
    """A LocalCluster worker ends when the process that started it (the ``build-many`` running the cohort,
    whose nanny spawned it) is gone.  Its workers are not daemonic (the mesher forks gmsh's child), so
    nothing else ends them: a ``build-many`` killed with SIGKILL left two workers building on."""

    name = "brachyprep-exit-with-parent"

    def setup(self, worker) -> None:
        parent = os.getppid()

        def watch() -> None:
            while True:
                time.sleep(PARENT_POLL_S)
                if os.getppid() != parent:
                    os._exit(1)

        threading.Thread(target=watch, daemon=True, name="brachyprep-parent-watch").start()
