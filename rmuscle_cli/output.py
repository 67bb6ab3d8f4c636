"""Output channels: with --json, stdout carries exactly one JSON object; everything else
(progress, tables, logs) goes to stderr or, in human mode, to stdout through rich."""

from __future__ import annotations

import json
import sys
from contextlib import contextmanager
from typing import Any

from rich.console import Console

PIPED_WIDTH = 400  # a table piped into a file or a bug report prints whole, never cut at 80 columns


def _console(stderr: bool) -> Console:
    stream = sys.stderr if stderr else sys.stdout
    return Console(stderr=stderr, width=None if stream.isatty() else PIPED_WIDTH)


err_console = _console(stderr=True)


def console(as_json: bool) -> Console:
    return err_console if as_json else _console(stderr=False)


_quiet = False  # `rmuscle --quiet`: no progress bars or spinners


def progress_console() -> Console:
    """Where progress bars and spinners go: a terminal's stderr (stdout keeps the result), nowhere under --quiet."""
    # a bar redrawn into a file or a pipe is noise (rich leaves a blank line there): terminals only
    return Console(stderr=True, quiet=_quiet or not sys.stderr.isatty())


def configure(verbose: bool, quiet: bool) -> None:
    """The CLI owns the process's logging: other libraries' warnings (Python's and transformers' own logger) are
    shown only under --verbose, each once; rMuscle's own log lines go to one handler (serve adds it)."""
    import logging
    import os
    import warnings

    global _quiet
    _quiet = quiet
    os.environ["TRANSFORMERS_VERBOSITY"] = "warning" if verbose else "error"  # read when transformers loads
    warnings.simplefilter("once" if verbose else "ignore")
    logging.getLogger("rmuscle").setLevel(logging.DEBUG if verbose else logging.INFO)
    # One root handler, installed before any library runs: a library's bare `logging.warning()` would otherwise
    # install basicConfig's, and a library that prints through its own handler and also propagates (transformers
    # does when CI is set) would print every line twice.
    root = logging.getLogger()
    if not any(isinstance(f, _Once) for h in root.handlers for f in h.filters):
        handler = logging.StreamHandler()
        handler.setLevel(logging.WARNING)
        handler.addFilter(_Once())
        root.addHandler(handler)
    _Once.verbose = verbose


class _Once:
    """Root-handler filter: a record a library's own handler has printed is not printed again; other libraries'
    warnings pass under --verbose only (their errors and rMuscle's warnings always)."""

    verbose = False

    def filter(self, record) -> bool:
        import logging

        name = record.name
        own = name == "rmuscle" or name.startswith("rmuscle.")
        if not own and record.levelno < logging.ERROR and not self.verbose:
            return False
        logger = logging.getLogger(name)
        while logger is not None and logger.parent is not None:  # the root itself has no parent
            if logger.handlers:
                return False
            if not logger.propagate:
                break
            logger = logger.parent
        return True


def emit_json(obj: Any) -> None:
    from runtime.jsonio import json_default

    sys.stdout.write(json.dumps(obj, indent=2, default=json_default) + "\n")


def storage_options(url: str) -> dict | None:
    """fsspec options from the environment for object-store URLs (e.g. a local S3 endpoint).

    RMUSCLE_S3_ENDPOINT points s3:// URLs at another server (moto, MinIO); credentials come from
    the usual AWS variables, as s3fs reads them."""
    import os

    if str(url).startswith("s3://") and os.environ.get("RMUSCLE_S3_ENDPOINT"):
        return {"client_kwargs": {"endpoint_url": os.environ["RMUSCLE_S3_ENDPOINT"]}}
    return None


@contextmanager
def unit_progress(what: str):
    """A bar over units of work (builders/units.py): done of total, running and failed, across a Ray cluster
    as in one process → the `on_progress` callback to hand the run."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

    with Progress(TextColumn(what), BarColumn(), MofNCompleteColumn(), TextColumn("{task.fields[state]}"),
                  TimeRemainingColumn(), console=progress_console(), transient=True) as bar:
        task = bar.add_task(what, total=None, state="")

        def update(p) -> None:
            state = f"{p.running} running on {p.workers} worker(s)" + (f", {p.failed} failed" if p.failed else "") + (
                f", {p.retried} retried" if p.retried else "") + (f", {p.resumed} kept" if p.resumed else "")
            bar.update(task, completed=p.done, total=p.total, state=state)

        yield update
