"""Faults outside the input: a full disk, a read-only folder, two builds into one folder, signals while the
bundle is written, a damaged bundle that must not be served as cached, temporaries a killed process left.
Each ends in exit 2 (or 130 / 143) with one line, no temporary file and no record claiming success.

The disk-full and read-only cases mount a small tmpfs (root only; skipped elsewhere)."""

from __future__ import annotations

import json
import os
import platform
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from helpers import SLOW_BUNDLE_WRITER

from brachyprep.cli.main import main
from brachyprep.pipeline.engine.cache import STALE_TEMPORARY_AGE, ArtifactStore
from brachyprep.pipeline.engine.fsutil import FolderLock
from brachyprep.runtime.bundle import BUNDLE_FILE_NAME, validate
from brachyprep.samples.generate import sample_dir


def _mount(where: Path, size: str):
    where.mkdir()
    proc = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(where)], capture_output=True)
    if proc.returncode != 0:
        pytest.skip("needs root to mount a tmpfs")
    try:
        yield where
    finally:
        subprocess.run(["umount", "-l", str(where)], capture_output=True)


@pytest.fixture()
def mount(tmp_path):
    """A 48 MB tmpfs (the sample's bundle is 115 MB)."""
    yield from _mount(tmp_path / "mnt", "48m")


@pytest.fixture()
def big_mount(tmp_path):
    """A 160 MB tmpfs: room for the sample's bundle; the test remounts it read-only."""
    yield from _mount(tmp_path / "mnt", "160m")


def _cached_build_args(sample_build, out: Path) -> list[str]:
    """Build the sample into ``out`` with the session build's cache: only the bundle is written."""
    return ["build", str(sample_dir()), "-o", str(out), "--cache-dir", str(sample_build.outdir / ".cache"), "-q"]


def test_a_full_disk_is_refused_before_the_bundle_is_written(sample_build, mount, capsys):
    out = mount / "out"
    out.mkdir()
    (out / "build.json").write_text('{"status": "ok"}')  # a previous build's record
    assert main(_cached_build_args(sample_build, out)) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "not enough free space for the bundle in" in err[0] and "MB needed" in err[0], err
    assert "free disk space there, or write elsewhere with -o" in err[0]
    assert not (out / BUNDLE_FILE_NAME).exists() and not list(out.glob(".*.tmp")) and not list(out.glob(".*.part"))
    record = json.loads((out / "build.json").read_text())
    assert record["status"] == "failed" and "not enough free space" in record["error"]


def test_a_read_only_output_folder_is_exit_2_naming_it(sample_build, sample_bundle, big_mount, capsys):
    mount = big_mount
    shutil.copy(sample_bundle, mount / BUNDLE_FILE_NAME)
    subprocess.run(["mount", "-o", "remount,ro", str(mount)], check=True)
    out = mount / "out"
    for argv, what in [
        (_cached_build_args(sample_build, out), "build output"),
        (
            ["simulate", str(mount / BUNDLE_FILE_NAME), "--hole", "D4", "--depth", "5", "-o", str(mount / "run"), "-q"],
            "run folder",
        ),
        (["report", str(mount / BUNDLE_FILE_NAME), "-q"], "quality report"),
    ]:
        assert main(argv) == 2, argv
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and f"cannot write the {what}" in err[0] and "Read-only file system" in err[0], err


def test_a_second_build_into_a_locked_folder_is_refused_with_the_holders_pid(sample_build, tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    with FolderLock(out):
        assert main(_cached_build_args(sample_build, out)) == 2
    err = capsys.readouterr().err
    assert f"is being written by another brachyprep process (pid {os.getpid()} on {platform.node()})" in err
    assert not (out / "build.json").exists()
    assert main(_cached_build_args(sample_build, out)) == 0  # released: the next build runs


@pytest.mark.parametrize("sig, code", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_a_signal_while_the_bundle_is_written_exits_128_plus_it_and_leaves_the_old_bundle(
    sample_build, tmp_path, sig, code
):
    out = tmp_path / "out"
    out.mkdir()
    old = bytearray(sample_build.outdir.joinpath(BUNDLE_FILE_NAME).read_bytes())
    old[-1] ^= 0xFF  # a changed old bundle: not intact, so the build writes a new one
    (out / BUNDLE_FILE_NAME).write_bytes(bytes(old))
    proc = subprocess.Popen(
        [sys.executable, "-c", SLOW_BUNDLE_WRITER, *_cached_build_args(sample_build, out)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        # a background job of a non-interactive shell starts with SIGINT ignored: Ctrl-C must still work
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN),
    )
    try:
        assert proc.stdout.readline().strip() == "WRITING"
        assert len(list(out.glob(f".{BUNDLE_FILE_NAME}.*.tmp"))) == 1
        proc.send_signal(sig)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == code, err
    assert f"interrupted by {signal.Signals(sig).name}" in err and "Traceback" not in err
    assert list(out.glob(".*.tmp")) == [] and list(out.glob(".*.part")) == []
    assert (out / BUNDLE_FILE_NAME).read_bytes() == bytes(old)
    record = json.loads((out / "build.json").read_text())
    assert record["status"] == "interrupted" and record["error"] == f"interrupted by {signal.Signals(sig).name}"


def test_a_bundle_damaged_in_place_is_not_served_as_cached(sample_build, tmp_path):
    out = tmp_path / "out"
    assert main(_cached_build_args(sample_build, out)) == 0
    path = out / BUNDLE_FILE_NAME
    import h5py

    with h5py.File(path, "r") as f:
        ds = f["/fem/kinv/block"]  # its largest chunk (compressed: a fixed node's zero rows take a few bytes)
        info = max((ds.id.get_chunk_info(i) for i in range(ds.id.get_num_chunks())), key=lambda c: c.size)
        assert info.size > 4064
        off = info.byte_offset
    with open(path, "r+b") as fh:  # same size, same build key: only the content differs
        fh.seek(off + 4000)
        b = fh.read(64)
        fh.seek(off + 4000)
        fh.write(bytes(x ^ 0x5A for x in b))
    assert not validate(path).ok
    assert main(_cached_build_args(sample_build, out)) == 0
    record = json.loads((out / "build.json").read_text())
    assert record["stages"]["bundle"]["status"] == "ran" and validate(path).ok


def test_temporaries_of_dead_processes_are_removed_live_ones_kept(tmp_path):
    store = ArtifactStore(tmp_path)
    folder = tmp_path / "s"
    folder.mkdir()
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    dead_pid = int(dead.stdout)
    stale = folder / f".k.abc123.{dead_pid}.tmp"
    stale.write_bytes(b"x" * 1000)  # a cache write killed with -9 ...
    recent = folder / f".k.ghi789.{dead_pid}.tmp"  # ... and one of a PID dead here: maybe another host's
    recent.write_bytes(b"z")
    old = time.time() - 2 * STALE_TEMPORARY_AGE
    os.utime(stale, (old, old))
    live = folder / f".k.def456.{os.getppid()}.tmp"  # another process still writing
    live.write_bytes(b"y")
    os.utime(live, (old, old))
    store.save("s", "k", {"a": 1})
    assert not stale.exists() and recent.exists() and live.exists()
    out = tmp_path / "out"
    out.mkdir()
    part = out / f".build.json.xyz.{dead_pid}.part"
    part.write_text("{")
    from brachyprep.pipeline.engine.fsutil import remove_stale_temporaries

    assert remove_stale_temporaries(out, ".*.part") == 1 and not part.exists()


def test_simulate_refuses_to_replace_a_run_folder_without_force(sample_bundle, tmp_path, capsys):
    run = tmp_path / "run"
    run.mkdir()
    (run / "frame_0001.png").write_bytes(b"earlier work")
    args = ["simulate", str(sample_bundle), "--hole", "D4", "--depth", "3", "-o", str(run), "-q"]
    assert main(args) == 2
    assert "run folder" in capsys.readouterr().err and (run / "frame_0001.png").exists()
    assert main([*args, "--force"]) == 0
    assert not (run / "frame_0001.png").exists() and (run / "forces.csv").exists()


def test_simulate_refuses_a_depth_beyond_the_tissue_naming_the_maximum(sample_bundle, tmp_path, capsys):
    from brachyprep.runtime.simulate import Simulator

    deepest = Simulator(sample_bundle).max_depth("D4")
    assert 60 < deepest < 100  # the mesh box's far face along D4's path
    assert main(["simulate", str(sample_bundle), "--hole", "D4", "--depth", "500", "-o", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"the path leaves the tissue at {deepest:.2f} mm" in err[0], err
    assert not (tmp_path / "r").exists()


def test_a_hole_off_the_target_is_a_warning_in_run_json(sample_bundle, tmp_path, capsys):
    run = tmp_path / "r"
    assert main(["simulate", str(sample_bundle), "--hole", "A1", "--depth", "3", "-o", str(run), "-q"]) == 0
    record = json.loads((run / "run.json").read_text())
    assert any("hole 'A1' is not over the target" in w for w in record["warnings"])


@pytest.mark.slow
def test_simulate_at_the_settings_that_raised_singular_matrix(sample_bundle, tmp_path):
    """issue 17: --depth 57.5 --speed 0.05 --trus-every 1150 ended in LinAlgError in runtime/trus.py."""
    run = tmp_path / "r"
    argv = ["simulate", str(sample_bundle), "--hole", "D4", "--depth", "57.5", "--speed", "0.05"]
    assert main([*argv, "--trus-every", "1150", "-o", str(run), "-q"]) == 0
    assert json.loads((run / "run.json").read_text())["trus_frames"] == 1
