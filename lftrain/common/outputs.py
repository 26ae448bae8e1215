"""Outputs that are folders of files (an evaluation report, a model folder): written whole or
not at all (docs/reliability.md). Single files go through :func:`lfsim.common.io.output_file`."""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path

from lfsim.common.errors import EnvironmentFailure, environment_failure
from lfsim.common.io import hold_lock

__all__ = ["staged_folder", "report_lock"]


@contextlib.contextmanager
def report_lock(out: Path, prog: str) -> Iterator[Path]:
    """One command at a time writes the report folder ``out``: hold the lock file
    ``.NAME.lock`` beside it (:func:`lfsim.common.io.hold_lock`; beside, so that the report
    itself stays whole or absent) for the command's whole run. A second command refuses at once
    (:class:`lfsim.common.io.LockHeld`, exit 2) naming the holder's pid, host and start. The
    lock file is removed on release (a refused or failed command leaves nothing beside)."""
    out = Path(out)
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise environment_failure(exc, exc.filename or out.parent) from None
    what = f"--out {out}: another {prog} is writing this report: "
    with hold_lock(out.parent / f".{out.name}.lock", what=what, remove=True) as lock:
        yield lock


@contextlib.contextmanager
def staged_folder(out: Path) -> Iterator[Path]:
    """A hidden folder beside ``out`` to write a report into; its files are moved into ``out``
    (renames on one file system: they cannot run out of space) only when the block succeeds,
    so a report is whole or absent. A failure while writing (disk full) is an
    :class:`lfsim.common.errors.EnvironmentFailure` naming the file under ``out``; the staging folder
    is removed either way."""
    out = Path(out)
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        stage = Path(tempfile.mkdtemp(prefix=f".{out.name}.partial-", dir=out.parent))
    except OSError as exc:
        raise environment_failure(exc, exc.filename or out.parent) from None
    try:
        try:
            yield stage
        except EnvironmentFailure as exc:  # name the file as it was meant to be, not the stage
            raise EnvironmentFailure(exc.path.replace(str(stage), str(out)), exc.reason) from None
        try:
            out.mkdir(parents=True, exist_ok=True)
            for f in sorted(stage.iterdir()):
                os.replace(f, out / f.name)
        except OSError as exc:
            raise environment_failure(exc, out) from None
    finally:
        shutil.rmtree(stage, ignore_errors=True)
