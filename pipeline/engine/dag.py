"""The stage registry: what each stage needs, reads from the scene, and produces.

A stage is a pure function ``func(*upstream_artifacts, cfg) -> artifact`` over
frozen dataclasses, with no I/O.  It is registered with the names of its inputs
(upstream stages, or the source ``"patient"``), a ``configure(scene) -> cfg``
function that picks the part of the scene it reads (the cache key hashes exactly
that object), and a version string.  The graph is the union of those inputs.
"""

from __future__ import annotations

import hashlib
import importlib
import inspect
import re
import sys
from dataclasses import dataclass, field
from typing import Any, Callable

from brachyprep.runtime.errors import ConfigError

__all__ = ["Stage", "register_stage", "STAGES", "SOURCE", "stage_order", "ancestors", "descendants", "PLANNED_STAGES"]

#: Name of the DAG's source node: the patient directory's files.
SOURCE = "patient"

#: The full pipeline as specified; stages not registered yet are shown as planned.
PLANNED_STAGES: dict[str, tuple[str, ...]] = {
    "extract": (SOURCE,),
    "cull": ("extract",),
    "tile": ("cull",),
    "mesh": ("tile",),
    "renumber": ("mesh",),
    "kinv": ("renumber",),
    "tag": ("renumber", "extract"),
    "report": ("renumber",),
    "bundle": ("extract", "tile", "renumber", "kinv", "tag", "report"),
}


@dataclass(frozen=True)
class Stage:
    name: str
    func: Callable[..., Any]
    inputs: tuple[str, ...]
    configure: Callable[[Any], Any]
    version: str
    summary: str
    #: Optional pure function artifact -> {file name: bytes} the runner writes to the output folder.
    outputs: Callable[[Any], dict[str, bytes]] | None = None
    #: A sink writes a file into the output folder itself (the one exception to "no I/O"):
    #: it is called with ``ctx=BuildContext`` and its cached artifact is reused only while
    #: ``intact(artifact, outdir)`` says the file it wrote is still there, unchanged.
    sink: bool = False
    intact: Callable[[Any, Any], bool] | None = None
    code_hash: str = field(default="", compare=False)


#: Registered stages by name, in registration order.
STAGES: dict[str, Stage] = {}


_IMPORT = re.compile(r"(?:from|import)\s+(brachyprep(?:\.\w+)+)")


def _module_hash(func: Callable[..., Any]) -> str:
    """SHA-256 (16 hex) of the source of the stage's module and of every brachyprep module it imports,
    transitively (also imports inside functions): a change to a helper module or to the named
    tolerances invalidates the stages that use them."""
    seen: dict[str, str] = {}
    todo = [func.__module__]
    while todo:
        name = todo.pop()
        if name in seen:
            continue
        try:
            module = sys.modules.get(name) or importlib.import_module(name)
            source = inspect.getsource(module)
        except (ImportError, OSError, TypeError):
            source = ""
        seen[name] = source
        todo.extend(m for m in _IMPORT.findall(source) if m not in seen)
    digest = hashlib.sha256()
    for name in sorted(seen):
        digest.update(name.encode() + b"\0" + seen[name].encode() + b"\0")
    return digest.hexdigest()[:16]


def register_stage(
    name: str,
    *,
    inputs: tuple[str, ...],
    configure: Callable[[Any], Any],
    version: str,
    outputs: Callable[[Any], dict[str, bytes]] | None = None,
    sink: bool = False,
    intact: Callable[[Any, Any], bool] | None = None,
) -> Callable[[Callable[..., Any]], Callable[..., Any]]:
    """Decorator registering a stage function (its docstring's first line is the summary)."""

    def deco(func: Callable[..., Any]) -> Callable[..., Any]:
        summary = (func.__doc__ or "").strip().splitlines()[0] if func.__doc__ else name
        STAGES[name] = Stage(
            name=name,
            func=func,
            inputs=tuple(inputs),
            configure=configure,
            version=version,
            summary=summary,
            outputs=outputs,
            sink=sink,
            intact=intact,
            code_hash=_module_hash(func),
        )
        return func

    return deco


def stage_order(stages: dict[str, Stage] | None = None) -> list[str]:
    """Topological order of the registered stages.

    Deterministic whatever order the stage modules were imported in: ties are
    broken by the position in ``PLANNED_STAGES``, then by registration order.
    """
    stages = STAGES if stages is None else stages
    order: list[str] = []
    state: dict[str, int] = {}

    def visit(n: str, chain: tuple[str, ...]) -> None:
        if state.get(n) == 2:
            return
        if state.get(n) == 1:
            raise ConfigError(f"stage graph has a cycle: {' -> '.join(chain + (n,))}")
        state[n] = 1
        for dep in stages[n].inputs:
            if dep == SOURCE:
                continue
            if dep not in stages:
                raise ConfigError(f"stage '{n}' needs stage '{dep}', which is not registered")
            visit(dep, chain + (n,))
        state[n] = 2
        order.append(n)

    planned = list(PLANNED_STAGES)
    registered = list(stages)
    for n in sorted(stages, key=lambda s: (planned.index(s) if s in planned else len(planned), registered.index(s))):
        visit(n, ())
    return order


def ancestors(name: str, stages: dict[str, Stage] | None = None) -> set[str]:
    """All stages ``name`` depends on, transitively (not including itself)."""
    stages = STAGES if stages is None else stages
    out: set[str] = set()
    todo = [d for d in stages[name].inputs if d != SOURCE]
    while todo:
        d = todo.pop()
        if d not in out:
            out.add(d)
            todo.extend(x for x in stages[d].inputs if x != SOURCE)
    return out


def descendants(name: str, stages: dict[str, Stage] | None = None) -> set[str]:
    """All stages that depend on ``name``, transitively."""
    stages = STAGES if stages is None else stages
    return {s for s in stages if name in ancestors(s, stages)}
