"""The DAG runner and its content-addressed cache, on small pure stages and on the sample."""

from __future__ import annotations

import json
import threading
import time
from dataclasses import dataclass

import numpy as np
import pytest

from brachyprep.pipeline.engine import dag
from brachyprep.pipeline.engine.build import build
from brachyprep.pipeline.engine.cache import ArtifactStore
from brachyprep.pipeline.engine.runner import run_build
from brachyprep.pipeline.engine.scene import Scene, scene_from_mapping
from brachyprep.runtime.errors import ConfigError, ContourError, InternalError
from brachyprep.samples.generate import sample_dir


class ListSource:
    """A source that is just data: the manifest is the data itself."""

    def __init__(self, values):
        self.values = values
        self.loads = 0

    def manifest(self):
        return [{"path": "values", "size": len(self.values), "sha256": str(self.values)}]

    def load(self):
        self.loads += 1
        return list(self.values)


@dataclass(frozen=True)
class Cfg:
    value: object


def _toy_dag(calls: list[str], sleep: float = 0.0) -> dict[str, dag.Stage]:
    """extract -> mesh -> {kinv (reads materials), tag} -> bundle: the real DAG's shape."""

    def stage(name, inputs, keys, fn):
        def run(*args):
            calls.append(name)
            if sleep:
                time.sleep(sleep)
            return fn(*args)

        def configure(scene: Scene):
            return Cfg(scene.subset(keys))

        return dag.Stage(
            name=name, func=run, inputs=inputs, configure=configure, version="1", summary=name, code_hash="x"
        )

    return {
        "extract": stage("extract", (dag.SOURCE,), ["input"], lambda src, cfg: sum(src)),
        "mesh": stage(
            "mesh", ("extract",), ["structures", "box.element_size"], lambda x, cfg: x * cfg.value["box.element_size"]
        ),
        "kinv": stage(
            "kinv", ("mesh",), ["materials"], lambda m, cfg: m + cfg.value["materials"]["prostate"]["youngs_modulus"]
        ),
        "tag": stage("tag", ("mesh", "extract"), ["tag"], lambda m, e, cfg: m - e),
        "bundle": stage("bundle", ("kinv", "tag"), [], lambda k, t, cfg: (k, t)),
    }


def test_second_run_is_all_cache_hits_and_material_change_reruns_only_kinv_and_bundle(tmp_path):
    calls: list[str] = []
    stages = _toy_dag(calls)
    src = ListSource([1, 2, 3])
    first = run_build(src, scene_from_mapping({}), tmp_path, stages=stages)
    assert first.ran == ["extract", "mesh", "kinv", "tag", "bundle"]
    assert first.artifacts["bundle"] == (84.06, 78)
    calls.clear()
    second = run_build(src, scene_from_mapping({}), tmp_path, stages=stages)
    assert second.cached == ["extract", "mesh", "kinv", "tag", "bundle"] and calls == []
    assert src.loads == 1  # the source is not even parsed on a full cache hit
    third = run_build(
        src, scene_from_mapping({"materials": {"prostate": {"youngs_modulus": 0.5}}}), tmp_path, stages=stages
    )
    assert third.ran == ["kinv", "bundle"]
    assert third.cached == ["extract", "mesh", "tag"]
    assert third.artifacts["bundle"] == (84.5, 78)
    record = json.loads((tmp_path / "build.json").read_text())
    assert record["cache_hits"] == ["extract", "mesh", "tag"]
    assert record["stages"]["kinv"]["status"] == "ran" and record["stages"]["kinv"]["seconds"] >= 0


def test_input_change_and_element_size_change_invalidate_downstream(tmp_path):
    calls: list[str] = []
    stages = _toy_dag(calls)
    run_build(ListSource([1, 2]), scene_from_mapping({}), tmp_path, stages=stages)
    r = run_build(ListSource([1, 2]), scene_from_mapping({"box": {"element_size": 10.0}}), tmp_path, stages=stages)
    assert r.ran == ["mesh", "kinv", "tag", "bundle"]
    r = run_build(ListSource([2, 1]), scene_from_mapping({"box": {"element_size": 10.0}}), tmp_path, stages=stages)
    # the source changed, extract re-ran, but its artifact (the sum) is the same: early cut-off
    assert r.ran == ["extract"] and r.cached == ["mesh", "kinv", "tag", "bundle"]


def test_force_until_and_unknown_stage(tmp_path):
    calls: list[str] = []
    stages = _toy_dag(calls)
    src = ListSource([1])
    r = run_build(src, scene_from_mapping({}), tmp_path, stages=stages, until="mesh")
    assert r.ran == ["extract", "mesh"] and set(r.records) == {"extract", "mesh"}
    r = run_build(src, scene_from_mapping({}), tmp_path, stages=stages, force=True)
    assert r.ran == ["extract", "mesh", "kinv", "tag", "bundle"]
    with pytest.raises(ConfigError, match=r"--until mesher: no such stage; stages: extract, mesh, kinv, tag, bundle"):
        run_build(src, scene_from_mapping({}), tmp_path, stages=stages, until="mesher")


def test_corrupt_or_truncated_cache_entries_are_rebuilt_not_served(tmp_path):
    calls: list[str] = []
    stages = _toy_dag(calls)
    src = ListSource([1, 2, 3])
    first = run_build(src, scene_from_mapping({}), tmp_path, stages=stages)
    store = ArtifactStore(tmp_path / ".cache")
    p_mesh = store.path("mesh", first.records["mesh"].key)
    blob = bytearray(p_mesh.read_bytes())
    blob[-1] ^= 0xFF  # flip a payload bit: checksum mismatch
    p_mesh.write_bytes(bytes(blob))
    p_tag = store.path("tag", first.records["tag"].key)
    p_tag.write_bytes(p_tag.read_bytes()[:20])  # half-written
    calls.clear()
    r = run_build(src, scene_from_mapping({}), tmp_path, stages=stages)
    assert r.ran == ["mesh", "tag"]
    assert r.artifacts["bundle"] == first.artifacts["bundle"]
    assert store.load("mesh", first.records["mesh"].key) is not None  # rewritten whole


def _forge(path, stage: str, key: str, payload: bytes, secret: bytes) -> None:
    """Write a well-formed entry (checksum right) authenticated with ``secret``."""
    import hashlib
    import zlib

    from brachyprep.pipeline.engine import cache

    digest = hashlib.sha256(payload).digest()
    packed = zlib.compress(payload)
    path.write_bytes(
        cache._HEADER.pack(cache._MAGIC, digest, cache._mac(secret, stage, key, digest), len(packed)) + packed
    )


class _Evil:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        import os

        return (os.system, (f"touch {self.marker}",))


def test_a_shared_cache_is_not_an_execution_path_nor_a_way_to_change_results(tmp_path):
    import pickle

    from brachyprep.pipeline.engine.cache import cache_key

    calls: list[str] = []
    stages = _toy_dag(calls)
    src = ListSource([1, 2, 3])
    first = run_build(src, scene_from_mapping({}), tmp_path, stages=stages)
    store = ArtifactStore(tmp_path / ".cache")
    k_mesh, k_kinv = first.records["mesh"].key, first.records["kinv"].key
    # someone without the key: a changed result (x 3, checksum recomputed) is not served
    _forge(store.path("kinv", k_kinv), "kinv", k_kinv, pickle.dumps(first.artifacts["kinv"] * 3), b"not the key" * 3)
    # someone with the key (leaked, or a team's shared one): a payload that runs a command is not run
    marker = tmp_path / "pwned"
    _forge(store.path("mesh", k_mesh), "mesh", k_mesh, pickle.dumps(_Evil(marker)), cache_key())
    calls.clear()
    r = run_build(src, scene_from_mapping({}), tmp_path, stages=stages)
    assert not marker.exists()
    assert r.ran == ["mesh", "kinv"] and r.artifacts["bundle"] == first.artifacts["bundle"]
    # an entry moved to another slot is not served either (the HMAC names stage and key)
    store.path("tag", first.records["tag"].key).write_bytes(store.path("kinv", k_kinv).read_bytes())
    assert store.load("tag", first.records["tag"].key) is None


def test_cache_entries_are_compressed_and_an_uncompressed_0_2_entry_is_a_miss(tmp_path):
    """Entries hold the pickle zlib-compressed (the sample's cache 41 -> 23 MiB); the digest, which later
    stages' keys hold, stays the pickle's, and an entry of the earlier layout (BPCACHE2, the pickle as is)
    is rebuilt, not misread."""
    import hashlib
    import pickle

    from brachyprep.pipeline.engine import cache

    store = ArtifactStore(tmp_path)
    value = {"tags": np.zeros((100, 480, 640), np.int16), "k": np.linspace(0.0, 1.0, 100_000)}
    saved = store.save("s", "k", value)
    size = store.path("s", "k").stat().st_size
    pickled = pickle.dumps(value, protocol=pickle.HIGHEST_PROTOCOL)
    assert size < 0.1 * len(pickled)
    assert saved.digest == hashlib.sha256(pickled).hexdigest() == cache.artifact_digest(value)
    hit = store.load("s", "k")
    assert hit is not None and hit.digest == saved.digest and np.array_equal(hit.value["k"], value["k"])
    digest = hashlib.sha256(pickled).digest()
    old = cache._HEADER.pack(b"BPCACHE2", digest, cache._mac(cache.cache_key(), "s", "k", digest), len(pickled))
    store.path("s", "k").write_bytes(old + pickled)
    assert store.load("s", "k") is None and not store.path("s", "k").exists()


def test_cache_save_is_atomic_no_temp_files_left(tmp_path):
    store = ArtifactStore(tmp_path)
    store.save("s", "k", {"a": 1})
    assert [p.name for p in (tmp_path / "s").iterdir()] == ["k.art"]


def test_jobs_run_independent_branches_concurrently(tmp_path):
    calls: list[str] = []
    stages = _toy_dag(calls, sleep=0.3)
    active, peak = [0], [0]
    lock = threading.Lock()
    for name in ("kinv", "tag"):
        inner = stages[name].func

        def wrapped(*a, _inner=inner):
            with lock:
                active[0] += 1
                peak[0] = max(peak[0], active[0])
            try:
                return _inner(*a)
            finally:
                with lock:
                    active[0] -= 1

        stages[name] = dag.Stage(**{**stages[name].__dict__, "func": wrapped})
    r = run_build(ListSource([1]), scene_from_mapping({}), tmp_path, stages=stages, jobs=2)
    assert peak[0] == 2  # kinv and tag overlapped
    assert r.artifacts["bundle"] == (14.06, 13)


def test_the_build_sizes_the_blas_pools_and_records_it(tmp_path):
    """Every stage runs with the BLAS threads the plan gives (free cores / jobs, or as asked), and
    build.json says what was chosen."""
    from threadpoolctl import threadpool_info

    from brachyprep.pipeline.engine.threads import available_cores, plan

    seen: dict[str, set] = {}
    stages = _toy_dag([])
    for name in ("kinv", "tag"):
        inner = stages[name].func

        def wrapped(*a, _inner=inner, _name=name):
            seen[_name] = {p["num_threads"] for p in threadpool_info() if p["user_api"] == "blas"}
            return _inner(*a)

        stages[name] = dag.Stage(**{**stages[name].__dict__, "func": wrapped})
    before = {p["num_threads"] for p in threadpool_info() if p["user_api"] == "blas"}
    r = run_build(ListSource([1]), scene_from_mapping({}), tmp_path, stages=stages, jobs=2, blas_threads=1)
    assert seen == {"kinv": {1}, "tag": {1}}
    assert {p["num_threads"] for p in threadpool_info() if p["user_api"] == "blas"} == before  # restored
    rec = json.loads(r.build_json.read_text())
    assert rec["threads"]["jobs"] == 2 and rec["threads"]["blas_threads"] == 1 and rec["peak_rss_mb"] > 0
    # the defaults: as many stages at once as free cores, one BLAS thread each (measured faster)
    p = plan()
    assert p.jobs == available_cores() and p.blas == 1 and p.source == "default"
    assert plan(jobs=1, blas=3).blas == 3 and plan(jobs=1, blas=3).source == "given"


def test_bad_jobs_and_blas_threads_are_one_line_and_exit_2(tmp_path, capsys):
    from brachyprep.cli.main import main

    for opt in ("--jobs", "--blas-threads"):
        assert main(["build", str(sample_dir()), "-o", str(tmp_path / "o"), opt, "0"]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and f"{opt} must be >= 1 (got 0)" in err[0], err


def test_stage_errors_are_recorded_and_bugs_become_internal_errors(tmp_path):
    def bad_input(src, cfg):
        raise ContourError("ROI 'x' is empty")

    def bug(src, cfg):
        return 1 / 0

    for func, exc, match in (
        (bad_input, ContourError, "ROI 'x'"),
        (bug, InternalError, "stage 'a' failed: ZeroDivisionError"),
    ):
        stages = {"a": dag.Stage("a", func, (dag.SOURCE,), lambda s: Cfg(None), "1", "a", code_hash="x")}
        with pytest.raises(exc, match=match):
            run_build(ListSource([1]), scene_from_mapping({}), tmp_path, stages=stages)
        record = json.loads((tmp_path / "build.json").read_text())
        assert record["status"] == "failed" and record["stages"]["a"]["status"] == "failed"


def test_cycles_and_missing_dependencies_are_config_errors():
    s = lambda n, i: dag.Stage(n, lambda *a: None, i, lambda sc: None, "1", n)  # noqa: E731
    with pytest.raises(ConfigError, match="cycle"):
        dag.stage_order({"a": s("a", ("b",)), "b": s("b", ("a",))})
    with pytest.raises(ConfigError, match="needs stage 'zz'"):
        dag.stage_order({"a": s("a", ("zz",))})


#: The real DAG in the runner's order (depth from the source, then name).
ALL_STAGES = ["extract", "cull", "template", "tile", "mesh", "renumber", "kinv", "report", "tag", "bundle"]


def test_sample_build_caches_and_reruns_only_what_a_change_touches(tmp_path):
    out = tmp_path / "out"
    first = build(sample_dir(), outdir=out)
    assert first.ran == ALL_STAGES
    record = json.loads((out / "build.json").read_text())
    assert record["status"] == "ok"
    assert {f["path"] for f in record["inputs"]["files"]} >= {"RS.dcm", "US_000.dcm", "US_011.dcm"}
    assert all(len(f["sha256"]) == 64 for f in record["inputs"]["files"])
    assert record["versions"]["pydicom"] != "not installed"
    second = build(sample_dir(), outdir=out)
    assert second.cached == ALL_STAGES and second.ran == []
    # A material change re-runs only kinv (the only stage that reads Young's moduli) and the bundle.
    scene = tmp_path / "material.toml"
    scene.write_text(
        (sample_dir() / "scene.toml").read_text().replace("youngs_modulus = 0.06", "youngs_modulus = 0.09")
    )
    changed = build(sample_dir(), outdir=out, scene_file=scene)
    assert changed.ran == ["kinv", "bundle"] and len(changed.cached) == 8
    # A culling change re-runs cull and what depends on it.
    scene.write_text((sample_dir() / "scene.toml").read_text().replace("threshold = 5.0", "threshold = 4.0"))
    third = build(sample_dir(), outdir=out, scene_file=scene)
    assert third.ran == ["cull", "tile", "mesh", "renumber", "kinv", "report", "tag", "bundle"]
    assert third.cached == ["extract", "template"]
    assert third.artifacts["cull"].stats["prostate"]["nodes_after"] == 152


def test_stage_order_does_not_depend_on_import_order():
    calls: list[str] = []
    stages = _toy_dag(calls)
    reversed_registration = dict(reversed(list(stages.items())))
    assert (
        dag.stage_order(reversed_registration)
        == dag.stage_order(stages)
        == ["extract", "mesh", "kinv", "tag", "bundle"]
    )
