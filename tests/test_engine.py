"""The engine's promises: a cache key that sees every helper, one declaration of the DAG, read-only
artifacts.  The key tests "touch" a module by handing the hasher a changed source: the same path a
real edit takes (the hasher reads each module's file; it imports nothing)."""

from __future__ import annotations

import json
from dataclasses import dataclass

import numpy as np
import pytest

from brachyprep.cli.main import main
from brachyprep.pipeline.engine import dag
from brachyprep.pipeline.engine.build import load_stages
from brachyprep.pipeline.engine.cache import ArtifactStore, freeze
from brachyprep.pipeline.engine.runner import run_build
from brachyprep.pipeline.engine.scene import scene_from_mapping
from brachyprep.runtime.errors import InternalError

P = "brachyprep.pipeline."
#: helper module -> the stages whose code key must change when it changes (and no other).  Written out
#: from the imports as a reader sees them; the mesh stage's `from brachyprep.pipeline.adapters import
#: gmshio` form is the one the old regex missed.
TOUCHES = {
    P + "adapters.gmshio": {"mesh", "renumber", "kinv", "report", "tag", "bundle"},
    P + "geometry.meshrepair": {"mesh", "renumber", "kinv", "report", "tag", "bundle"},
    P + "geometry.frames": {"extract"},
    P + "adapters.dicomio": {"extract"},
    P + "engine.strictness": {"extract"},
    P + "geometry.tiling": {"tile", "mesh", "renumber", "kinv", "report", "tag", "bundle"},
    P + "geometry.template": {"template", "mesh", "renumber", "kinv", "report", "tag", "bundle"},
    P + "adapters.sparsesolve": {"kinv", "bundle"},
    "brachyprep.runtime.fem": {"kinv", "report", "tag", "bundle"},  # report reads 10-node bundles
    "brachyprep.runtime.template": {"template", "mesh", "renumber", "kinv", "report", "tag", "bundle"},
    "brachyprep.runtime.bundle": {"report", "bundle"},
    "brachyprep.runtime.tolerances": {
        "extract",
        "cull",
        "template",
        "tile",
        "mesh",
        "renumber",
        "kinv",
        "report",
        "tag",
        "bundle",
    },
}


@pytest.fixture(scope="module")
def stages():
    return load_stages()


def _source(module: str) -> bytes:
    import importlib.util

    return open(importlib.util.find_spec(module).origin, "rb").read()


@pytest.mark.parametrize("helper", sorted(TOUCHES))
def test_touching_a_helper_changes_exactly_the_keys_of_the_stages_that_use_it(stages, helper):
    touched = {helper: _source(helper) + b"\n# touched\n"}
    base = {n: dag.code_hash(s.func.__module__)[0] for n, s in stages.items()}
    assert base == {n: s.code_hash for n, s in stages.items()}  # what registration hashed, unless a file changed since
    changed = {n for n, s in stages.items() if dag.code_hash(s.func.__module__, touched)[0] != base[n]}
    assert changed == TOUCHES[helper]


def test_a_stage_key_covers_its_own_module_and_nothing_unrelated(stages):
    for name, st in stages.items():
        own = st.func.__module__
        assert dag.code_hash(own, {own: _source(own) + b"\n# touched\n"})[0] != st.code_hash, name
    # the runner, the cache and the CLI do not make artifacts: editing them re-runs nothing
    for unrelated in (P + "engine.runner", P + "engine.cache", "brachyprep.cli.main", "brachyprep.runtime.simulate"):
        assert not any(unrelated in s.modules for s in stages.values()), unrelated


def test_the_installed_version_and_third_party_versions_are_in_every_key(stages, monkeypatch):
    mesh = stages["mesh"]
    monkeypatch.setattr(dag, "package_version", lambda: "999.0")
    assert dag.code_hash(mesh.func.__module__)[0] != mesh.code_hash
    monkeypatch.undo()
    versions = dict(dag._distribution_versions())
    versions["gmsh"] = "gmsh 0.0.1"
    monkeypatch.setattr(dag, "_distribution_versions", lambda: versions)
    assert dag.code_hash(mesh.func.__module__)[0] != mesh.code_hash  # a new gmsh may mesh differently
    assert dag.code_hash(stages["cull"].func.__module__)[0] == stages["cull"].code_hash  # cull does not use gmsh


def test_the_dag_is_declared_once_and_stages_prints_it(stages, capsys):
    assert not hasattr(dag, "PLANNED_STAGES")
    assert main(["stages", "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert [r["stage"] for r in rows] == dag.stage_order(stages)
    assert {r["stage"]: tuple(r["inputs"]) for r in rows} == {n: s.inputs for n, s in stages.items()}
    assert {r["stage"]: r["code_hash"] for r in rows} == {n: s.code_hash for n, s in stages.items()}
    by = {r["stage"]: r for r in rows}
    assert by["mesh"]["inputs"] == ["tile", "template"] and by["kinv"]["inputs"] == ["renumber", "template"]
    assert P + "adapters.gmshio" in by["mesh"]["modules"]


@dataclass(frozen=True)
class Art:
    values: np.ndarray
    nested: tuple


class Src:
    def manifest(self):
        return [{"path": "x", "size": 1, "sha256": "0"}]

    def load(self):
        return None


def test_artifacts_are_read_only_when_made_and_when_loaded_from_the_cache(tmp_path):
    calls = []

    def make(src, cfg):
        calls.append("make")
        return Art(np.arange(4.0), ({"a": np.ones(2)},))

    def poison(art, cfg):
        art.values[0] = 99.0  # a stage changing its input in place
        return art

    mk = lambda name, f, inputs: dag.Stage(name, f, inputs, lambda s: None, "1", name, code_hash="x")  # noqa: E731
    ok = {"a": mk("a", make, (dag.SOURCE,))}
    first = run_build(Src(), scene_from_mapping({}), tmp_path, stages=ok)
    art = first.artifacts["a"]
    assert not art.values.flags.writeable and not art.nested[0]["a"].flags.writeable
    second = run_build(Src(), scene_from_mapping({}), tmp_path, stages=ok)
    assert second.cached == ["a"] and not second.artifacts["a"].values.flags.writeable
    bad = {**ok, "b": mk("b", poison, ("a",))}
    with pytest.raises(InternalError, match="stage 'b' failed: ValueError: assignment destination is read-only"):
        run_build(Src(), scene_from_mapping({}), tmp_path, stages=bad)
    assert ArtifactStore(tmp_path / ".cache").load("a", first.records["a"].key).value.values[0] == 0.0


def test_the_sample_build_artifacts_are_read_only(sample_build):
    import scipy.sparse as sp

    m, k = sample_build.artifacts["renumber"], sample_build.artifacts["kinv"]
    for arr in (m.points, m.tets, m.region, m.fixed, k.block, k.nodes):
        assert not arr.flags.writeable
    assert sp.issparse(k.K) and not k.K.data.flags.writeable
    assert freeze(m) is m
