"""Cohort builds (``brachyprep build-many``): a Dask LocalCluster of 2 workers on generated patients (good
ones, one with a damaged RTSTRUCT, one whose scene makes meshing fail), against ``brachyprep build`` of
each; resume; the process pool; the retry policy; a worker killed mid-build."""

from __future__ import annotations

import json
import os
import signal
import threading
import time
from pathlib import Path

import pytest

from brachyprep.cli.main import main
from brachyprep.pipeline.engine import cohort
from brachyprep.pipeline.engine.build import build
from brachyprep.runtime.bundle import validate
from brachyprep.runtime.bundlecheck import content_digest
from brachyprep.samples.synthetic import cohort as make_cohort

pytest.importorskip("distributed")


@pytest.fixture(scope="module")
def patients(tmp_path_factory) -> list[Path]:
    return make_cohort(tmp_path_factory.mktemp("cohort") / "in", 4, seed=11, bad=1, mesh_failures=1)


@pytest.fixture(scope="module")
def references(patients, tmp_path_factory) -> dict[str, str]:
    """Each good patient's bundle content as ``brachyprep build`` makes it (its own output folder and cache)."""
    root = tmp_path_factory.mktemp("reference")
    out = {}
    for p in patients:
        if p.name[0].isdigit():
            r = build(p, outdir=root / p.name, jobs=2)
            out[p.name] = content_digest(r.outdir / "bundle.vtkhdf")
    return out


@pytest.fixture(scope="module")
def dask_run(patients, tmp_path_factory):
    out = tmp_path_factory.mktemp("dask") / "out"
    rc = main(["build-many", str(patients[0].parent), "-o", str(out), "--workers", "2", "-q"])
    return rc, out


def _rows(out: Path) -> dict[str, dict]:
    return {r["label"]: r for r in json.loads((out / cohort.COHORT_JSON).read_text())["patients"]}


def test_good_patients_build_as_brachyprep_build_does_and_failures_stay_local(dask_run, references):
    rc, out = dask_run
    rows = _rows(out)
    assert rc == 2  # two patients' inputs were refused
    assert set(rows) == {p for p in references} | {"bad-00", "meshfail-00"}
    for label, digest in references.items():
        r = rows[label]
        assert r["status"] == "built", r
        assert r["content_sha256"] == digest, label  # the same bundle, dataset by dataset
        assert validate(out / label / "bundle.vtkhdf").ok
        assert r["nodes"] > 300 and 15.0 <= r["dihedral_min_deg"] < r["dihedral_max_deg"] <= 150.0
        assert r["quality_ok"] is True and r["kinv_residual"] < 1e-10 and r["bundle_mb"] > 0.5
        assert r["hausdorff_mm"] is None or 0.0 < r["hausdorff_mm"] < 5.0
        assert set(r["stages"]) >= {"extract", "mesh", "kinv", "bundle"} and r["peak_rss_mb"] > 50
    bad, meshfail = rows["bad-00"], rows["meshfail-00"]
    assert bad["status"] == "failed" and bad["attempts"] == 1
    assert "RS.dcm" in bad["error"] and "damaged DICOM" in bad["error"] and "(fix: " in bad["error"]
    assert meshfail["status"] == "failed" and "fixed.patch_radius" in meshfail["error"]
    assert "mesh" not in meshfail["stages"] and "tile" in meshfail["stages"]  # it got as far as the mesher
    for r in rows.values():
        assert "\n" not in r.get("error", "") and str(out) not in json.dumps(r)


def test_the_summary_lists_failures_first_and_names_no_patient_path(dask_run, patients):
    _, out = dask_run
    record = json.loads((out / cohort.COHORT_JSON).read_text())
    assert [r["status"] for r in record["patients"]][:2] == ["failed", "failed"]
    assert record["counts"]["built"] == 4 and record["counts"]["failed"] == 2 and record["status"] == "failed"
    assert record["scheduler"] == {"kind": "local", "workers": 2, "address": None}
    text = (out / cohort.COHORT_JSON).read_text() + (out / cohort.COHORT_HTML).read_text()
    assert str(patients[0].parent) not in text
    page = (out / cohort.COHORT_HTML).read_text()
    assert page.count("<tr class=") == 6 and 'href="00-plain/quality.html"' in page and "sortBy(" in page


def test_resume_rebuilds_nothing_and_a_changed_scene_rebuilds_its_patient(dask_run, patients, tmp_path):
    _, out = dask_run
    before = {p: (out / p.name / "build.json").stat().st_mtime_ns for p in patients if p.name[0].isdigit()}
    args = ["build-many", str(patients[0].parent), "-o", str(out), "--scheduler", "processes", "--workers", "2", "-q"]
    assert main([*args, "--resume"]) == 2
    rows = _rows(out)
    assert {rows[p.name]["status"] for p in before} == {"resumed"}
    assert all((out / p.name / "build.json").stat().st_mtime_ns == t for p, t in before.items())
    assert rows["bad-00"]["status"] == "failed"  # a failed patient is tried again, and fails again
    # a scene change: that patient is rebuilt (its cached early stages reused), the others stay
    changed = patients[1]
    scene = changed / "scene.toml"
    text = scene.read_text()
    try:
        scene.write_text(text.replace("element_size = 7.0", "element_size = 7.5", 1))
        assert main([*args, "--resume"]) == 2
        rows = _rows(out)
        assert rows[changed.name]["status"] == "built" and "extract" in rows[changed.name]["cached"]
        assert {rows[p.name]["status"] for p in before if p != changed} == {"resumed"}
    finally:
        scene.write_text(text)


def test_anonymise_labels_patients_and_their_folders_by_a_keyed_hash(patients, tmp_path):
    out = tmp_path / "anon"
    one = tmp_path / "list.txt"
    one.write_text(f"# one bad patient\n{patients[4]}\n")
    assert main(["build-many", str(one), "-o", str(out), "--scheduler", "inline", "--anonymise", "-q"]) == 2
    (row,) = _rows(out).values()
    assert row["label"].startswith("p") and len(row["label"]) == 1 + cohort.ANON_DIGITS
    assert (out / row["label"] / "build.json").is_file() and not (out / patients[4].name).exists()
    text = (out / cohort.COHORT_JSON).read_text()
    assert patients[4].name not in text and str(patients[4]) not in text


def test_an_internal_error_is_retried_once_then_recorded(patients, tmp_path, monkeypatch):
    calls = []
    real = cohort._build

    def flaky(job):
        calls.append(job.label)
        if len(calls) == 1 or job.label == patients[5].name:
            raise RuntimeError("transient")
        return real(job)

    monkeypatch.setattr(cohort, "_build", flaky)
    listing = tmp_path / "list.txt"
    listing.write_text(f"{patients[0]}\n{patients[5]}\n")
    res = cohort.run_cohort(listing, tmp_path / "out", scheduler="inline")
    rows = {r["label"]: r for r in res.rows}
    assert rows[patients[0].name]["status"] == "built" and rows[patients[0].name]["attempts"] == 2
    bad = rows[patients[5].name]
    assert bad["status"] == "error" and bad["attempts"] == 2 and "RuntimeError: transient" in bad["error"]
    assert res.exit_code == 1 and calls.count(patients[5].name) == 2


def test_bad_cohort_arguments_are_one_line_and_exit_2(tmp_path, capsys, patients, monkeypatch):
    monkeypatch.setattr(cohort, "SCHEDULER_CONNECT_S", 2)
    (tmp_path / "empty").mkdir()
    twins = tmp_path / "twins.txt"
    (tmp_path / "a" / "00-plain").mkdir(parents=True)
    twins.write_text(f"{patients[0]}\n{tmp_path / 'a' / '00-plain'}\n")
    for args, words in (
        ([str(tmp_path / "empty")], "no patient folders"),
        ([str(tmp_path / "nothing")], "no such folder or list file"),
        ([str(twins)], "two patient folders are named '00-plain'"),
        ([str(patients[0].parent), "--scheduler", "slurm"], "not a scheduler"),
        ([str(patients[0].parent), "--scheduler", "tcp://127.0.0.1:9"], "cannot reach a Dask scheduler"),
        ([str(patients[0].parent), "--workers", "0"], "--workers must be >= 1"),
    ):
        assert main(["build-many", *args, "-o", str(tmp_path / "o")]) == 2, args
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and words in err[0] and "(fix: " in err[0], err


@pytest.mark.slow
def test_a_worker_killed_mid_build_is_recovered(patients, references, tmp_path):
    import dask
    from distributed import Client, LocalCluster

    out = tmp_path / "out"
    listing = tmp_path / "list.txt"
    listing.write_text("".join(f"{p}\n" for p in patients[:3]))
    victim = patients[2].name
    killed: list[int] = []
    with dask.config.set({"distributed.worker.daemon": False}):
        with LocalCluster(n_workers=2, threads_per_worker=1, memory_limit=0, dashboard_address=None) as cluster:
            with Client(cluster) as client:
                pids = client.run(os.getpid)

                def kill_when_building():
                    deadline = time.monotonic() + 120
                    while time.monotonic() < deadline and not killed:
                        if (out / victim / "build.json").exists() or (out / victim / ".brachyprep.lock").exists():
                            for worker, keys in client.processing().items():
                                if any(victim in str(k) for k in keys):
                                    os.kill(pids[worker], signal.SIGKILL)
                                    killed.append(pids[worker])
                                    return
                        time.sleep(0.05)

                t = threading.Thread(target=kill_when_building)
                t.start()
                res = cohort.run_cohort(listing, out, scheduler=cluster.scheduler_address)
                t.join()
    assert killed, "the victim's build was never seen running"
    rows = {r["label"]: r for r in res.rows}
    assert res.exit_code == 0 and {r["status"] for r in rows.values()} == {"built"}
    assert rows[victim]["content_sha256"] == references[victim]
    assert validate(out / victim / "bundle.vtkhdf").ok


def test_without_dask_the_local_scheduler_names_the_extra_and_processes_still_works(patients, tmp_path):
    import subprocess
    import sys
    import textwrap

    block = textwrap.dedent("""
        import sys
        class B:
            def find_spec(self, n, p=None, t=None):
                if n.split('.')[0] in ('distributed', 'dask'): raise ImportError(n)
        sys.meta_path.insert(0, B())
        from brachyprep.cli.main import main
        sys.exit(main(sys.argv[1:]))
    """)
    listing = tmp_path / "list.txt"
    listing.write_text(f"{patients[4]}\n")  # the damaged one: refused at once
    base = [sys.executable, "-c", block, "build-many", str(listing)]
    proc = subprocess.run([*base, "-o", str(tmp_path / "a")], capture_output=True, text=True)
    assert proc.returncode == 2 and proc.stderr.count("\n") == 1, proc.stderr
    assert "needs dask.distributed" in proc.stderr and "brachyprep[cohort]" in proc.stderr
    proc = subprocess.run(
        [*base, "-o", str(tmp_path / "b"), "--scheduler", "processes"], capture_output=True, text=True
    )
    assert proc.returncode == 2 and "bad-00: failed: RS.dcm: damaged DICOM file" in proc.stderr, proc.stderr


def test_a_cache_entry_being_made_is_waited_for_and_reused(tmp_path):
    from brachyprep.pipeline.engine.cache import ArtifactStore

    store = ArtifactStore(tmp_path / "cache")
    order = []
    with store.claim("mesh", "k1") as waited:
        assert waited is False
        seen = []
        t = threading.Thread(target=lambda: seen.append(_claim_and_load(store, order)))
        t.start()
        time.sleep(0.5)
        assert t.is_alive()  # the second maker waits while the first holds the entry
        store.save("mesh", "k1", {"nodes": 7})
        order.append("saved")
    t.join(10)
    assert seen == [(True, {"nodes": 7})] and order == ["saved", "second"]
    assert not (tmp_path / "cache" / "mesh" / ".k1.lock").exists()


def _claim_and_load(store, order):
    with store.claim("mesh", "k1") as waited:
        order.append("second")
        hit = store.load("mesh", "k1")
        return waited, hit.value if hit else None


def test_two_builds_of_the_same_files_at_once_make_each_stage_once(patients, tmp_path):
    import shutil
    import subprocess
    import sys

    a, b = tmp_path / "a", tmp_path / "b"
    shutil.copytree(patients[0], a)
    shutil.copytree(patients[0], b)
    cache = tmp_path / "cache"
    procs = [
        subprocess.Popen(
            [
                sys.executable,
                "-m",
                "brachyprep.cli",
                "build",
                str(p),
                "-o",
                str(tmp_path / f"out-{p.name}"),
                "--cache-dir",
                str(cache),
                "-q",
            ]
        )
        for p in (a, b)
    ]
    assert [p.wait(300) for p in procs] == [0, 0]
    records = [json.loads((tmp_path / f"out-{p.name}" / "build.json").read_text()) for p in (a, b)]
    for stage in records[0]["stages"]:
        ran = [r["stages"][stage]["status"] for r in records]
        if stage == "bundle":  # each output folder gets its own file (the entry's file is not in the other folder)
            assert ran == ["ran", "ran"]
        else:
            assert sorted(ran) == ["cached", "ran"], (stage, ran)
    digests = {content_digest(tmp_path / f"out-{p.name}" / "bundle.vtkhdf") for p in (a, b)}
    assert len(digests) == 1


@pytest.mark.slow
@pytest.mark.parametrize("scheduler", ["local", "processes"])
def test_sigterm_stops_the_cohort_writes_its_summary_and_leaves_no_worker(patients, tmp_path, scheduler):
    import subprocess
    import sys

    out = tmp_path / "out"
    proc = subprocess.Popen(
        [sys.executable, "-m", "brachyprep.cli", "build-many", str(patients[0].parent), "-o", str(out),
         "--workers", "2", "--scheduler", scheduler],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and not any(out.glob("*/.brachyprep.lock")):
        time.sleep(0.1)  # until a build holds its folder
    assert any(out.glob("*/.brachyprep.lock"))
    children = subprocess.run(["pgrep", "-P", str(proc.pid)], capture_output=True, text=True).stdout.split()
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 143, err
    assert err.strip().splitlines()[-1] == "brachyprep build-many: interrupted by SIGTERM; temporary files removed"
    record = json.loads((out / cohort.COHORT_JSON).read_text())
    assert record["status"] == "interrupted" and record["counts"]["not-run"] >= 1
    time.sleep(2)
    alive = [c for c in children if Path(f"/proc/{c}").exists()]
    assert children and not alive, alive


@pytest.mark.slow
def test_a_killed_build_many_takes_its_local_workers_with_it(patients, tmp_path):
    import subprocess
    import sys

    from brachyprep.pipeline.engine import daskplugins

    out = tmp_path / "out"
    proc = subprocess.Popen(
        [sys.executable, "-m", "brachyprep.cli", "build-many", str(patients[0].parent), "-o", str(out),
         "--workers", "2", "-q"],
    )  # fmt: skip
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and not any(out.glob("*/.brachyprep.lock")):
        time.sleep(0.1)
    workers = subprocess.run(["pgrep", "-P", str(proc.pid), "-f", "spawn_main"], capture_output=True, text=True)
    workers = workers.stdout.split()
    assert len(workers) == 2
    proc.kill()  # SIGKILL: no clean-up of its own; the workers (not daemonic) see their parent gone
    proc.wait(10)
    time.sleep(3 * daskplugins.PARENT_POLL_S + 1)
    assert not [w for w in workers if Path(f"/proc/{w}").exists()]


@pytest.mark.slow
def test_a_pool_worker_killed_mid_build_is_rescheduled(patients, references, tmp_path):
    import subprocess

    out = tmp_path / "out"
    listing = tmp_path / "list.txt"
    listing.write_text("".join(f"{p}\n" for p in patients[:2]))
    killed: list[str] = []

    def kill_a_worker():
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            if any(out.glob("*/.brachyprep.lock")):
                ps = subprocess.run(
                    ["pgrep", "-P", str(os.getpid()), "-f", "spawn_main"], capture_output=True, text=True
                )
                pids = ps.stdout.split()
                if pids:
                    os.kill(int(pids[0]), signal.SIGKILL)
                    killed.append(pids[0])
                    return
            time.sleep(0.05)

    t = threading.Thread(target=kill_a_worker)
    t.start()
    res = cohort.run_cohort(listing, out, scheduler="processes", workers=2)
    t.join()
    assert killed
    rows = {r["label"]: r for r in res.rows}
    assert res.exit_code == 0 and {r["status"] for r in rows.values()} == {"built"}
    assert max(r["attempts"] for r in rows.values()) == 2  # the broken pool's patients ran again
    for label, r in rows.items():
        assert r["content_sha256"] == references[label]
