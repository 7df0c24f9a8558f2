"""The run directory is checked at start: writable and with room, before any part starts.

A recorder, bridge or companion that meets a read-only or full disk mid-run would crash or lose the
recording; checking at start turns that into one clear line and exit code 2. Logs, tlogs and agent
files all live under the run directory, so the same check covers them.
"""
from __future__ import annotations

import shutil
from pathlib import Path

SUBDIRS = ("logs", "tlogs", "agents")


class OutputDirError(ValueError):
    """The run directory cannot take a run; the message names the directory and the reason."""


def check_output_dir(out: Path, min_free_mb: float) -> None:
    """Create `out` and its subdirectories, prove each writable, and require `min_free_mb` free on its filesystem."""
    for d in (out, *(out / s for s in SUBDIRS)):
        try:
            d.mkdir(parents=True, exist_ok=True)
            probe = d / ".write-test"
            probe.write_bytes(b"x")
            probe.unlink()
        except OSError as exc:
            raise OutputDirError(f"output directory {d} is not writable: {exc.strerror or exc}") from exc
    free_mb = shutil.disk_usage(out).free / 1e6
    if free_mb < min_free_mb:
        raise OutputDirError(f"output directory {out} has {free_mb:.1f} MB free, "
                             f"less than [sitl] min_free_mb = {min_free_mb:g} MB")


# what `trackjam sitl` writes into a run directory: a directory holding one of the first three holds a run
RUN_MARKERS = ("recording.mcap", "report.json", "run.json")
RUN_FILES = ("recording.mcap", "report.json", "report.html", "run.json", "scenario.toml", "chaos.jsonl", "links.json",
             "gcs.toml", "recording.json")
RUN_GLOBS = ("*.png", "*.svg")


def previous_run(out: Path) -> str | None:
    """The marker file of a run already in `out`, if any."""
    return next((m for m in RUN_MARKERS if (out / m).exists()), None)


def refuse_or_clear_previous_run(out: Path, force: bool) -> None:
    """An existing run is kept unless `force`; with it, what trackjam wrote there goes (nothing else is touched)."""
    marker = previous_run(out) if out.is_dir() else None
    if marker is None:
        return
    if not force:
        raise OutputDirError(f"output directory {out} holds a previous run ({marker}): "
                             f"choose another --out, or add --force to replace it")
    for name in RUN_FILES:
        (out / name).unlink(missing_ok=True)
    for pattern in RUN_GLOBS:
        for f in out.glob(pattern):
            f.unlink()
    for sub in SUBDIRS:
        if (out / sub).is_dir():
            shutil.rmtree(out / sub)
