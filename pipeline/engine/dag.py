"""The stage registry: what each stage needs, reads from the scene, and produces.

A stage is a pure function ``func(*upstream_artifacts, cfg) -> artifact`` over
frozen dataclasses, with no I/O.  It is registered with the names of its inputs
(upstream stages, or the source ``"patient"``), a ``configure(scene) -> cfg``
function that picks the part of the scene it reads (the cache key hashes exactly
that object), and a version string.  The graph is the union of those inputs.
"""

from __future__ import annotations

import ast
import functools
import hashlib
import importlib.util
from collections.abc import Callable
from dataclasses import dataclass, field
from importlib import metadata
from pathlib import Path
from typing import Any

from brachyprep.runtime.errors import ConfigError
from brachyprep.runtime.version import package_version

__all__ = [
    "Stage",
    "register_stage",
    "STAGES",
    "SOURCE",
    "stage_order",
    "ancestors",
    "descendants",
    "code_hash",
    "module_closure",
    "package_version",
]

#: Name of the DAG's source node: the patient directory's files.
SOURCE = "patient"


@dataclass(frozen=True)
class Stage:
    name: str
    func: Callable[..., Any]
    inputs: tuple[str, ...]
    configure: Callable[[Any], Any]
    version: str
    summary: str
    #: Optional pure function artifact (and, if it takes a second argument, the scene: to identify the files,
    #: not to make them) -> {file name: bytes} the runner writes to the output folder.
    outputs: Callable[..., dict[str, bytes]] | None = None
    #: A sink writes a file into the output folder itself (the one exception to "no I/O"):
    #: it is called with ``ctx=BuildContext`` and its cached artifact is reused only while
    #: ``intact(artifact, outdir)`` says the file it wrote is still there, unchanged.
    sink: bool = False
    intact: Callable[[Any, Any], bool] | None = None
    #: what the cache key knows of the stage's code (see :func:`code_hash`)
    code_hash: str = field(default="", compare=False)
    #: the brachyprep modules hashed into ``code_hash``
    modules: tuple[str, ...] = field(default=(), compare=False)


#: Registered stages by name, in registration order.
STAGES: dict[str, Stage] = {}


#: The distribution whose modules the closure walks; other top-level imports are recorded by version.
_PACKAGE = "brachyprep"


@functools.cache
def _module_file(name: str) -> Path | None:
    """The source file of module ``name`` without importing it (None if it is not a source module)."""
    try:
        spec = importlib.util.find_spec(name)
    except (ImportError, ValueError, AttributeError):
        return None
    if spec is None or not spec.origin or not spec.origin.endswith(".py"):
        return None
    return Path(spec.origin)


def _imported_modules(name: str, tree: ast.AST, is_package: bool) -> tuple[set[str], set[str]]:
    """(brachyprep modules, other top-level packages) named by every import statement of a module's
    syntax tree: at module level, inside functions, or under ``if TYPE_CHECKING:`` (a stage that
    names an upstream artifact's type may call its methods).  ``from x import y`` counts ``x`` and,
    where ``y`` is a submodule, ``x.y`` as well."""
    ours: set[str] = set()
    others: set[str] = set()

    def add(mod: str) -> None:
        if mod.split(".")[0] == _PACKAGE:
            ours.add(mod)
        elif mod and mod.split(".")[0] != "__future__":
            others.add(mod.split(".")[0])

    package = name if is_package else name.rpartition(".")[0]
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                add(alias.name)
        elif isinstance(node, ast.ImportFrom):
            base = (
                importlib.util.resolve_name("." * node.level + (node.module or ""), package)
                if node.level
                else node.module
            )
            if not base:
                continue
            add(base)
            base_file = _module_file(base) if base.split(".")[0] == _PACKAGE else None
            if base_file is not None and base_file.name == "__init__.py":  # only a package has submodules
                for alias in node.names:
                    if alias.name != "*" and _module_file(f"{base}.{alias.name}") is not None:
                        ours.add(f"{base}.{alias.name}")
    return ours, others


@functools.lru_cache(maxsize=256)
def _dependencies(name: str, data: bytes, is_package: bool) -> tuple[frozenset[str], frozenset[str]] | None:
    """:func:`_imported_modules` of one module's source, parsed once per process (the stages share
    most of their modules)."""
    try:
        tree = ast.parse(data)
    except SyntaxError:
        return None
    ours, theirs = _imported_modules(name, tree, is_package)
    return frozenset(ours), frozenset(theirs)


def module_closure(root: str, sources: dict[str, bytes] | None = None) -> tuple[dict[str, bytes], set[str]]:
    """Every brachyprep module ``root`` imports, transitively, with its source bytes, and the other
    top-level packages they import.

    The walk reads each module's syntax tree (so imports inside functions count too) and resolves
    names with :func:`importlib.util.find_spec`, importing no module itself.  A module's parent
    packages belong to it (their ``__init__`` runs on import).  ``sources`` overrides a module's
    source (tests use it to "touch" a helper).
    """
    sources = sources or {}
    seen: dict[str, bytes] = {}
    others: set[str] = set()
    todo = [root]
    while todo:
        name = todo.pop()
        if name in seen:
            continue
        path = _module_file(name)
        if name in sources:
            data = sources[name]
        elif path is not None:
            data = path.read_bytes()
        else:
            continue  # a namespace package (brachyprep itself) or a compiled module: no source of ours
        seen[name] = data
        parts = name.split(".")
        todo.extend(".".join(parts[:i]) for i in range(2, len(parts)))
        is_package = path is not None and path.name == "__init__.py"
        deps = _dependencies(name, data, is_package)
        if deps is None:
            continue  # not valid Python: hashed as bytes all the same
        ours, theirs = deps
        todo.extend(m for m in ours if m not in seen)
        others |= theirs
    return seen, others


@functools.cache
def _distribution_versions() -> dict[str, str]:
    """Top-level import name -> "distribution version" for the installed distributions."""
    out: dict[str, str] = {}
    for top, dists in metadata.packages_distributions().items():
        names = []
        for d in sorted(set(dists)):
            try:
                names.append(f"{d} {metadata.version(d)}")
            except metadata.PackageNotFoundError:
                continue
        out[top] = ", ".join(names)
    return out


def code_hash(module: str, sources: dict[str, bytes] | None = None) -> tuple[str, tuple[str, ...]]:
    """SHA-256 (16 hex) of what a stage's code is: the source of its module and of every brachyprep
    module it imports, transitively; the installed brachyprep version; and the versions of the
    third-party packages those modules import (a new gmsh may mesh differently).  Also returns the
    names of the brachyprep modules hashed (``brachyprep stages --json`` lists them)."""
    closure, others = module_closure(module, sources)
    versions = _distribution_versions()
    digest = hashlib.sha256()
    digest.update(b"brachyprep " + package_version().encode() + b"\0")
    for name in sorted(closure):
        digest.update(name.encode() + b"\0" + hashlib.sha256(closure[name]).digest())
    for top in sorted(others):
        digest.update(f"{top}={versions.get(top, '')}".encode() + b"\0")
    return digest.hexdigest()[:16], tuple(sorted(closure))


def register_stage(
    name: str,
    *,
    inputs: tuple[str, ...],
    configure: Callable[[Any], Any],
    version: str,
    outputs: Callable[..., dict[str, bytes]] | None = None,
    sink: bool = False,
    intact: Callable[[Any, Any], bool] | None = None,
) -> Callable[[Callable[..., Any]], Callable[..., Any]]:
    """Decorator registering a stage function (its docstring's first line is the summary)."""

    def deco(func: Callable[..., Any]) -> Callable[..., Any]:
        summary = (func.__doc__ or "").strip().splitlines()[0] if func.__doc__ else name
        digest, modules = code_hash(func.__module__)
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
            code_hash=digest,
            modules=modules,
        )
        return func

    return deco


def stage_order(stages: dict[str, Stage] | None = None) -> list[str]:
    """Topological order of the registered stages.

    Deterministic whatever order the stage modules were imported in: by the longest path from the
    source, then by name.
    """
    stages = STAGES if stages is None else stages
    depth: dict[str, int] = {}
    state: dict[str, int] = {}

    def visit(n: str, chain: tuple[str, ...]) -> int:
        if state.get(n) == 2:
            return depth[n]
        if state.get(n) == 1:
            raise ConfigError(f"stage graph has a cycle: {' -> '.join(chain + (n,))}")
        state[n] = 1
        d = 0
        for dep in stages[n].inputs:
            if dep == SOURCE:
                continue
            if dep not in stages:
                raise ConfigError(f"stage '{n}' needs stage '{dep}', which is not registered")
            d = max(d, visit(dep, chain + (n,)) + 1)
        state[n], depth[n] = 2, d
        return d

    for n in stages:
        visit(n, ())
    return sorted(stages, key=lambda n: (depth[n], n))  # every input is shallower than its stage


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
