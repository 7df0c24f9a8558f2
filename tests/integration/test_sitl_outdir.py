"""Data (issue 7): an unwritable or full run directory is an error at start, not a crash mid-run.

`trackjam sitl` exits with code 2 and one line naming the directory and the reason before any part
starts (no part log is written). Tests run as root, for whom permission bits mean nothing, so the
unwritable and full directories are real mounts: a read-only tmpfs and a 1 MB tmpfs in a private
mount namespace (`unshare -m`), and a file where the directory should be.
"""
from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from tests.integration.team import scenario_text

ROOT = Path(__file__).resolve().parents[2]
needs_mount = pytest.mark.skipif(os.geteuid() != 0 or shutil.which("unshare") is None,
                                 reason="private tmpfs mounts need root and unshare")


def _sitl(sc: Path, out: Path, mount: str = "") -> subprocess.CompletedProcess[str]:
    """`trackjam sitl` on `out`; with `mount`, in a private mount namespace where `mount` was run first.

    Inside the namespace, the part logs present after the run are listed on stdout (`LOGS: ...`).
    """
    argv = [sys.executable, "-m", "companion.cli.main", "sitl", str(sc), "--out", str(out), "--timeout", "30"]
    if mount:
        argv = ["unshare", "-m", "sh", "-c", f'{mount} && "$@"; rc=$?; echo LOGS: $(ls -A {out}/logs 2>/dev/null); exit $rc',
                "sh", *argv]
    return subprocess.run(argv, capture_output=True, text=True, cwd=ROOT, timeout=60)


def _assert_refused(proc: subprocess.CompletedProcess[str], directory: Path, reason: str) -> str:
    line = proc.stderr.strip()
    assert proc.returncode == 2, proc.stdout[-2000:] + proc.stderr[-2000:]
    assert "\n" not in line and "Traceback" not in line, line
    assert str(directory) in line and reason in line, line
    return line


@pytest.fixture()
def scenario(tmp_path: Path) -> Path:
    sc = tmp_path / "outdir.toml"
    sc.write_text(scenario_text("outdir", 2, 23100, 23600, steps=5))
    return sc


def test_file_where_the_run_directory_should_be(tmp_path: Path, scenario: Path) -> None:
    blocker = tmp_path / "afile"
    blocker.write_text("not a directory")
    out = blocker / "run"
    line = _assert_refused(_sitl(scenario, out), out, "not writable")
    assert "Not a directory" in line
    print(f"FIGURE file as run directory: exit 2, {line!r}")


def test_logs_path_taken_by_a_file(tmp_path: Path, scenario: Path) -> None:
    out = tmp_path / "run"
    out.mkdir()
    (out / "logs").write_text("in the way")
    _assert_refused(_sitl(scenario, out), out / "logs", "not writable")


@needs_mount
def test_read_only_run_directory(tmp_path: Path, scenario: Path) -> None:
    mnt = tmp_path / "ro"
    mnt.mkdir()
    out = mnt / "run"
    proc = _sitl(scenario, out, f"mount -t tmpfs -o size=64m tmpfs {mnt} && mount -o remount,ro {mnt}")
    line = _assert_refused(proc, out, "Read-only file system")
    print(f"FIGURE read-only run directory: exit 2, {line!r}")


@needs_mount
def test_full_run_directory_is_refused_below_the_stated_minimum(tmp_path: Path, scenario: Path) -> None:
    mnt = tmp_path / "small"
    mnt.mkdir()
    out = mnt / "run"
    proc = _sitl(scenario, out, f"mount -t tmpfs -o size=1m tmpfs {mnt}")
    line = _assert_refused(proc, out, "min_free_mb = 50 MB")
    assert proc.stdout.strip() == "LOGS:", proc.stdout  # no part started: no part log in the run directory
    print(f"FIGURE full run directory: exit 2, {line!r}")


@needs_mount
def test_really_full_filesystem_with_a_low_minimum_is_refused_as_unwritable(tmp_path: Path) -> None:
    sc = tmp_path / "outdir0.toml"
    sc.write_text(scenario_text("outdir0", 2, 23110, 23610, steps=5, sitl_extra="min_free_mb = 0"))
    mnt = tmp_path / "full"
    mnt.mkdir()
    out = mnt / "run"
    # fill the tmpfs completely (dd stops at ENOSPC), then nothing more fits
    fill = f"mount -t tmpfs -o size=1m tmpfs {mnt} && mkdir -p {out}/logs {out}/tlogs {out}/agents && " \
           f"(dd if=/dev/zero of={mnt}/fill bs=4k 2>/dev/null || true)"
    proc = _sitl(sc, out, fill)
    _assert_refused(proc, out, "No space left on device")


def test_a_previous_run_is_refused_unless_force(tmp_path: Path, scenario: Path) -> None:
    out = tmp_path / "run"
    (out / "logs").mkdir(parents=True)
    (out / "recording.mcap").write_bytes(b"an earlier run")
    (out / "logs" / "bridge.log").write_text("old")
    (out / "notes.txt").write_text("the user's")
    line = _assert_refused(_sitl(scenario, out), out, "previous run (recording.mcap)")
    assert "--force" in line and (out / "recording.mcap").read_bytes() == b"an earlier run"
    from sim_bridge.sitl.outdir import refuse_or_clear_previous_run

    refuse_or_clear_previous_run(out, force=True)  # what --force does before the run starts
    assert not (out / "recording.mcap").exists() and not (out / "logs").exists()
    assert (out / "notes.txt").read_text() == "the user's"  # nothing trackjam did not write is touched


def test_a_port_in_use_is_named_with_the_process_holding_it(tmp_path: Path) -> None:
    import os
    import socket

    sc = tmp_path / "ports.toml"
    sc.write_text(scenario_text("ports", 2, 23120, 23620, steps=5))
    with socket.socket() as s:
        s.bind(("127.0.0.1", 23121))  # companion 1's Zenoh port
        s.listen()
        proc = _sitl(sc, tmp_path / "run")
    line = _assert_refused(proc, Path("port 23121"), "companion 1's Zenoh port")
    assert f"in use by PID {os.getpid()} (" in line, line
    print(f"FIGURE port clash: exit 2, {line!r}")
