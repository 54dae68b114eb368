"""Long jobs of ``fabscan serve`` (a calibration step, a scan): one at a time, in a worker thread.

A :class:`Job` runs a function ``fn(job)`` in its own thread. The function reports through the job
(:meth:`Job.progress`, :meth:`Job.stage`, :meth:`Job.note`) and calls :meth:`Job.checkpoint` where it
may stop: there a paused job waits and a cancelled one raises :class:`Cancelled`. :meth:`Job.ask`
shows the user a message (e.g. "hold the board in a new pose") and waits for :meth:`Job.answer`.
:class:`JobRunner` runs one job at a time and refuses a second with :class:`Busy` (one line that names
the running job). Every change bumps :attr:`JobRunner.version`, which the page's event stream watches.
"""

from __future__ import annotations

import itertools
import logging
import threading
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from calib.errors import FabScanError

log = logging.getLogger("fabscan.serve")

RUNNING, PAUSED, DONE, FAILED, CANCELLED = "running", "paused", "done", "failed", "cancelled"


class Cancelled(FabScanError):
    """The user cancelled the job."""


class Busy(FabScanError):
    """A device job is already running."""


@dataclass
class Job:
    """One long job: what it is, where it is, and how it ended (see the module docstring).

    ``done``/``total``: frames (or other units) of the current stage, ``total`` None when unknown;
    ``result``: a JSON-able dict the job leaves for the page; ``error``: one line.
    """

    id: int
    kind: str
    title: str
    state: str = RUNNING
    stage_text: str = "starting"
    done: int = 0
    total: int | None = None
    started: float = field(default_factory=time.time)
    finished: float | None = None
    log: list[str] = field(default_factory=list)
    result: dict[str, Any] | None = None
    error: str | None = None
    prompt: str | None = None
    live: Any = None  # a scan's reconstruction.live.LiveFeeder, for the growing cloud
    _changed: Callable[[], None] = field(default=lambda: None, repr=False)
    _resume: threading.Event = field(default_factory=threading.Event, repr=False)
    _cancel: threading.Event = field(default_factory=threading.Event, repr=False)
    _answered: threading.Event = field(default_factory=threading.Event, repr=False)

    def __post_init__(self) -> None:
        self._resume.set()

    # ---- reporting, from the job's thread
    def stage(self, text: str, total: int | None = None) -> None:
        """A new stage: its text, and how many units it has (None: unknown)."""
        self.stage_text, self.done, self.total = text, 0, total
        self.note(text)

    def progress(self, done: int, total: int | None) -> None:
        """``done`` of ``total`` units of the stage; also a checkpoint."""
        self.done, self.total = int(done), None if total is None else int(total)
        self._changed()
        self.checkpoint()

    def note(self, line: str) -> None:
        """A line for the job's log (shown on the page)."""
        self.log.append(line)
        del self.log[:-200]
        self._changed()

    def checkpoint(self) -> None:
        """Wait here while paused; raise :class:`Cancelled` once cancelled."""
        while not self._resume.wait(0.1):
            if self._cancel.is_set():
                break
        if self._cancel.is_set():
            raise Cancelled("cancelled")

    def ask(self, message: str) -> None:
        """Show ``message`` and wait until the user answers (raises :class:`Cancelled` on cancel)."""
        self._answered.clear()
        self.prompt = message
        self.note(message)
        try:
            while not self._answered.wait(0.1):
                if self._cancel.is_set():
                    raise Cancelled("cancelled")
        finally:
            self.prompt = None
            self._changed()

    # ---- control, from the server's threads
    def pause(self) -> None:
        if self.state == RUNNING:
            self._resume.clear()
            self.state = PAUSED
            self._changed()

    def resume(self) -> None:
        if self.state == PAUSED:
            self.state = RUNNING
            self._resume.set()
            self._changed()

    def cancel(self) -> None:
        if self.state in (RUNNING, PAUSED):
            self._cancel.set()
            self._resume.set()
            self._changed()

    def answer(self) -> None:
        self._answered.set()

    @property
    def active(self) -> bool:
        return self.state in (RUNNING, PAUSED)

    @property
    def cancelling(self) -> bool:
        return self._cancel.is_set() and self.active

    def snapshot(self) -> dict[str, Any]:
        """The job as the page sees it (JSON-able)."""
        end = self.finished or time.time()
        return {"id": self.id, "kind": self.kind, "title": self.title, "state": self.state,
                "cancelling": self.cancelling, "stage": self.stage_text, "done": self.done, "total": self.total,
                "seconds": round(end - self.started, 1), "log": self.log[-12:], "result": self.result,
                "error": self.error, "prompt": self.prompt,
                "points": None if self.live is None else int(self.live.points)}


class JobRunner:
    """Runs one :class:`Job` at a time in a worker thread; keeps the last few for the page."""

    def __init__(self, keep: int = 20) -> None:
        self._lock = threading.Lock()
        self._ids = itertools.count(1)
        self.jobs: list[Job] = []
        self.keep = keep
        self.version = 0
        self._thread: threading.Thread | None = None

    def _bump(self) -> None:
        self.version += 1

    @property
    def current(self) -> Job | None:
        """The running (or paused) job, else None."""
        with self._lock:
            return next((j for j in reversed(self.jobs) if j.active), None)

    @property
    def latest(self) -> Job | None:
        with self._lock:
            return self.jobs[-1] if self.jobs else None

    def get(self, job_id: int) -> Job:
        with self._lock:
            for j in self.jobs:
                if j.id == job_id:
                    return j
        raise FabScanError(f"there is no job {job_id}")

    def submit(self, kind: str, title: str, fn: Callable[[Job], dict[str, Any] | None]) -> Job:
        """Start ``fn(job)`` in a worker thread; :class:`Busy` if a job is running already."""
        with self._lock:
            running = next((j for j in self.jobs if j.active), None)
            if running is not None:
                raise Busy(f"the scanner is busy: '{running.title}' is running ({running.stage_text}); "
                           "wait for it to finish or cancel it")
            job = Job(next(self._ids), kind, title, _changed=self._bump)
            self.jobs.append(job)
            del self.jobs[:-self.keep]
            self._bump()
        self._thread = threading.Thread(target=self._run, args=(job, fn), name=f"fabscan-job-{job.id}", daemon=True)
        self._thread.start()
        return job

    def _run(self, job: Job, fn: Callable[[Job], dict[str, Any] | None]) -> None:
        try:
            job.result = fn(job) or {}
            job.state = DONE
            job.note(f"{job.title}: done in {time.time() - job.started:.1f} s")
        except Cancelled:
            job.state = CANCELLED
            job.note(f"{job.title}: cancelled")
        except FabScanError as e:
            job.error = str(e).splitlines()[0] if str(e) else type(e).__name__
            job.state = FAILED
            job.note(f"error: {job.error}")
        except BaseException as e:  # a bug: its traceback goes to the server's log, one line to the page
            log.error("job %s (%s) failed:\n%s", job.id, job.title, traceback.format_exc())
            job.error = f"internal error ({type(e).__name__}); the server's log has the details"
            job.state = FAILED
            job.note(f"error: {job.error}")
        finally:
            job.finished = time.time()
            job.prompt = None
            self._bump()

    def wait(self, timeout: float | None = None) -> None:
        """Wait for the current job's thread to end (tests, shutdown)."""
        t = self._thread
        if t is not None:
            t.join(timeout)
