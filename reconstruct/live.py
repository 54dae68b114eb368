"""Reconstruction while the scan is taken: every turntable position's frames go to the extractor and the
triangulator as they arrive, so the points are ready when the last frame is.

:class:`LiveReconstruction` is fed each recorded frame (``acquire``'s capture sequence calls it with the
image it has just written, ``acquire scan --rig RIG --reconstruct OUT``). It keeps the frames of the current
turntable position; when the table moves on, they form one work unit — the same unit, processed by the same
worker, as ``reconstruct`` makes from the capture on disk (:mod:`reconstruct.scan`) — and go to a pool of
threads through a bounded queue (the capture waits when the workers fall behind: memory stays at a few frames
per worker whatever the scan's length). :meth:`LiveReconstruction.finish` then runs the rest of
``reconstruct`` on the points (table, filters, normals, sigma, mesh) without decoding a frame again, so live and
offline give the same files. A failure in a worker (a frame of a resumed capture that cannot be read) stops the
scan at the next frame with one line; :meth:`LiveReconstruction.finish_partial` keeps the points so far, flagged
partial in the report.

Frames: the turntable frame at step 0, mm, as everywhere in ``reconstruct``.
"""

from __future__ import annotations

import os
import threading
import time
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path
import numpy as np

from acquire.capture import Frame, read_capture
from calib.camera_model import check_image_size
from calib.errors import FabScanError, FormatError
from calib.rig import read_rig
from reconstruct.scan import (ReconstructOptions, ReconstructResult, _UnitResult, _Unit, _Worker, collect_units,
                              laser_colours, open_scan, reconstruct_capture)

__all__ = ["LiveReconstruction"]


class LiveReconstruction:
    """The points of a scan capture made while it is being written.

    capture_dir: the scan capture being written (its ``capture.json`` must exist: the capture writer makes it
    before the first frame); rig_path: the rig to reconstruct with; out_dir: where ``finish`` writes what
    ``reconstruct`` writes; options: :class:`reconstruct.scan.ReconstructOptions` (``workers``: the threads;
    ``parallel`` must be ``thread``); max_pending: work units queued or in work at most (default 2 per worker).
    Frames that the capture already holds (a resumed scan) are read from disk by :meth:`add_existing`.
    Raises FabScanError (one line) for a capture that is not a scan, a rig without the capture's lasers or
    for another image size.
    """

    def __init__(self, capture_dir: Path | str, rig_path: Path | str, out_dir: Path | str,
                 options: ReconstructOptions | None = None, max_pending: int | None = None):
        self.capture_dir = Path(capture_dir)
        self.rig_path = Path(rig_path)
        self.out_dir = Path(out_dir)
        self.options = options or ReconstructOptions()
        self.options.check()
        if self.options.parallel != "thread":
            raise FabScanError("a live reconstruction runs on threads (parallel 'thread')")
        capture = read_capture(self.capture_dir)
        if capture.kind != "scan":
            raise FormatError(f"{capture.path}: is a {capture.kind} capture, not a scan")
        if not self.rig_path.is_file():
            raise FormatError(f"{self.rig_path}: no such rig file")
        rig = read_rig(self.rig_path)
        for meta in capture.lasers:
            rig.laser(int(meta.get("id", 0)))  # a one-line FormatError for a missing one
        check_image_size(rig.load_camera(), capture.image_size, f"{capture.path}")
        colours, _ = laser_colours(capture, rig, self.options.laser_colour)
        self._frame_index: dict[str, int] = {}
        self._worker = _Worker(capture, rig, self._frame_index, self.options, colours)
        # what the workers and finish need, imported now and not after the last frame (trimesh alone: ~1.5 s)
        import trimesh.exchange.ply  # noqa: F401  the points' writer
        import reconstruct.export  # noqa: F401
        import reconstruct.mesh  # noqa: F401
        import reconstruct.stripe_fit  # noqa: F401  the compiled fit, loaded before the threads need it
        import reconstruct.table  # noqa: F401
        from reconstruct.normals_kernel import pca_normals_from_neighbours

        pca_normals_from_neighbours(np.zeros((1, 3)), np.zeros((1, 1), np.int64))  # its compiled code loaded now

        workers = self.options.workers or os.cpu_count() or 1
        self._pool = ThreadPoolExecutor(workers, thread_name_prefix="live-reconstruct")
        self._slots = threading.BoundedSemaphore(max_pending or 2 * workers)
        self._futures: list[Future] = []
        self._held: list[tuple[Frame, np.ndarray | None]] = []
        self._step: int | None = None
        self._frames = 0
        self._points = 0
        self._lock = threading.Lock()
        self._error: BaseException | None = None
        self._t0 = time.perf_counter()
        self._closed = False

    # ------------------------------------------------------------------ feeding

    @property
    def points(self) -> int:
        """Points triangulated so far (before any filter)."""
        return self._points

    def points_so_far(self, max_points: int | None = None) -> tuple[np.ndarray, np.ndarray | None]:
        """The points triangulated so far, unfiltered: positions (N,3) mm in the turntable frame and their
        colours (N,3) uint8 RGB or None, in capture order; at most ``max_points`` (evenly thinned), for a
        display that grows with the scan."""
        done = [f.result() for f in list(self._futures) if f.done() and f.exception() is None]
        done = [r for r in done if len(r.positions)]
        if not done:
            return np.empty((0, 3)), None
        pos = np.concatenate([r.positions for r in done])
        col = np.concatenate([r.colors for r in done]) if all(r.colors is not None for r in done) else None
        if max_points is not None and len(pos) > max_points:
            pick = np.linspace(0, len(pos) - 1, int(max_points)).astype(np.intp)
            pos, col = pos[pick], None if col is None else col[pick]
        return pos, col

    def add_existing(self) -> int:
        """Feed the frames the capture already holds (a resumed scan), read from disk by the workers; how many."""
        frames = read_capture(self.capture_dir).frames
        for f in frames[self._frames:]:
            self.add(f, None)
        return len(frames)

    def add(self, frame: Frame, image: np.ndarray | None) -> None:
        """One recorded frame, in capture order, with the image as stored (None: read it from the capture).

        Raises the first error of a worker (FabScanError) so that the scan stops at the next frame."""
        self._raise_failure()
        self._frame_index[frame.file] = self._frames
        self._frames += 1
        if self._step is not None and frame.turntable_step != self._step:
            self._submit()
        self._step = frame.turntable_step
        self._held.append((frame, image))

    def _submit(self) -> None:
        held, self._held = self._held, []
        if not held:
            return
        laser = [f for f, _ in held if f.role == "laser"]
        backgrounds = {(f.pose_key, f.laser_step): f for f, _ in held if f.role == "background"}
        textures = [f for f, _ in held if f.role == "texture"]
        pairs = tuple((lf, backgrounds.get((lf.pose_key, lf.laser_step))) for lf in laser)
        if not pairs:
            return
        images = {f.file: img for f, img in held if img is not None}
        unit = _Unit(laser[0].turntable_step, pairs, textures[0] if textures and self.options.colour else None, images)
        self._slots.acquire()  # the capture waits here when the workers fall behind
        future = self._pool.submit(self._work, unit)
        self._futures.append(future)

    def _work(self, unit: _Unit) -> _UnitResult:
        try:
            res = self._worker(unit)
            with self._lock:
                self._points += len(res.positions)
            return res
        except BaseException as e:  # kept for the capture's thread: it stops the scan at the next frame
            with self._lock:
                if self._error is None:
                    self._error = e
            raise
        finally:
            self._slots.release()

    def _raise_failure(self) -> None:
        if self._error is not None:
            e = self._error
            if isinstance(e, FabScanError):
                raise FabScanError(str(e)) from None
            raise FabScanError(f"live reconstruction failed: {e}") from None

    # ------------------------------------------------------------------ results

    def _collect(self) -> tuple[list[_UnitResult], int]:
        self._submit()
        self._closed = True
        results = []
        for f in self._futures:
            try:
                results.append(f.result())
            except BaseException:
                pass
        self._pool.shutdown(wait=True)
        return results, len(self._futures)

    def finish(self) -> ReconstructResult:
        """The last position's unit, then everything ``reconstruct`` does after triangulating, into ``out_dir``.
        Raises FabScanError if a worker failed (see :meth:`finish_partial`)."""
        results, units = self._collect()
        self._raise_failure()
        return self._write(results, units, partial=False)

    def finish_partial(self) -> ReconstructResult | None:
        """After a failed or interrupted scan: the points of the units that were done, written as a partial
        result (the report says ``partial``); None when there are none."""
        results, units = self._collect()
        if not any(len(r.positions) for r in results):
            return None
        return self._write(results, len(results), partial=True)

    def abort(self) -> None:
        """Stop without writing anything (the work in progress is waited for, nothing queued is started)."""
        if not self._closed:
            self._closed = True
            for f in self._futures:
                f.cancel()
            self._pool.shutdown(wait=True, cancel_futures=True)

    def _write(self, results: list[_UnitResult], units: int, partial: bool) -> ReconstructResult:
        wall = time.perf_counter() - self._t0
        scan = open_scan(self.capture_dir, self.rig_path, self.options.laser_colour)
        raw, stats = collect_units(scan, results, units, wall)
        stats["counts"]["live"] = True
        stats["counts"]["partial"] = partial
        return reconstruct_capture(self.capture_dir, self.rig_path, self.out_dir, self.options, triangulated=(raw, stats))


class LiveFeeder:
    """``on_image`` for a capture sequence (:func:`acquire.sequences.run_capture`): starts a
    :class:`LiveReconstruction` when the first frame is recorded (the capture exists then; a resumed
    capture's earlier frames are fed from disk first) and feeds it every frame. ``reconstruction`` is None
    until then."""

    def __init__(self, capture_dir: Path | str, rig_path: Path | str, out_dir: Path | str,
                 options: ReconstructOptions | None = None):
        self.args = (Path(capture_dir), Path(rig_path), Path(out_dir), options)
        self.reconstruction: LiveReconstruction | None = None

    def __call__(self, frame: Frame, image: np.ndarray) -> None:
        if self.reconstruction is None:
            self.reconstruction = LiveReconstruction(*self.args)
            earlier = read_capture(self.args[0]).frames[:-1]  # the capture already lists this frame
            for f in earlier:
                self.reconstruction.add(f, None)
        self.reconstruction.add(frame, image)

    @property
    def points(self) -> int:
        return 0 if self.reconstruction is None else self.reconstruction.points
