"""The 3D scene's planned path, its animation and the executed trace (a part of :class:`ConsoleScene`).

The newest ``tip_path`` preview job is drawn as the tip's path (green, red when infeasible) and
the swept backbone; ``POST /api/console/preview/play`` animates it once (the backbone along
the plan's times); while a path job executes, the measured tip leaves a trace, kept on screen
after the job until it is cleared. A follow-the-leader session's path is drawn the same way, with
the swept backbone of the body fed along it. :class:`PlanAnimation` is a mixin of
:class:`backend.scene.server.ConsoleScene`: it draws on the line handles the scene's build
made (``_path``, ``_swept``, ``_preview``, ``_trace``, ``_follow_path``, ``_follow_swept``) and keeps its state on the scene.
"""

from __future__ import annotations

import time

import numpy as np

from backend.scene.geometry import PATH_BAD_COLOUR, PATH_COLOUR, polyline_segments
from model.kinematics import world_joint_centres
from model.planning import follow_the_leader

#: m of feed between two backbones of a follow-the-leader session's swept backbone
FOLLOW_SWEPT_STEP = 0.01


class PlanAnimation:
    """The plan, its animation and the trace; see the module docstring."""

    # ------------------------------------------------------------------ jobs: plan and trace
    # The runtime tells the scene when a job starts and ends (``job_started``, ``job_ended``, from
    # the job's lane thread). Jobs are not polled from the store: a listing decodes every result
    # (previews, experiments) while holding the GIL, long enough to make the control loop late.
    def job_started(self, job) -> None:
        if job.kind == "tip_path" and job.params.get("action") == "execute":
            self._trace_start = job.id

    def job_ended(self, job, state) -> None:
        if job.kind != "tip_path":
            return
        if job.params.get("action") == "execute":
            self._trace_end = job.id
        elif job.params.get("action") == "preview" and getattr(state, "value", state) == "succeeded":
            self._plan_pending = (job.id, time.monotonic())   # its result is stored just after this

    def _latest_plan(self) -> None:
        """At start: the newest preview job's plan, if there is one (one decode, once)."""
        try:
            jobs = self.runtime.store.list(kind="tip_path", limit=5)
        except Exception:  # noqa: BLE001 - no store (tests) or closing
            return
        preview = next((j for j in jobs if j.params.get("action") == "preview" and j.state.value == "succeeded"
                        and isinstance(j.result, dict) and "preview" in j.result), None)
        if preview is not None:
            self._show_plan(preview.result)
            self._plan_job = preview.id          # after it is drawn: readers take it as "shown"

    def _watch_jobs(self, snap) -> None:
        if self._trace_start is not None:
            self._trace_job, self._trace_start = self._trace_start, None
            self._trace_points = []
        if self._trace_end is not None:
            if self._trace_end == self._trace_job:
                self._trace_job = None                 # keep the trace on screen; stop extending it
            self._trace_end = None
        pending = self._plan_pending
        if pending is None or self.runtime.store is None:
            return
        job_id, since = pending
        job = self.runtime.store.get(job_id)
        if job is not None and job.state.value == "succeeded" and isinstance(job.result, dict) \
                and "preview" in job.result:
            self._plan_pending = None
            self._show_plan(job.result)
            self._plan_job = job_id              # after it is drawn: readers take it as "shown"
        elif time.monotonic() - since > 5.0:
            self._plan_pending = None

    def _show_plan(self, result: dict) -> None:
        pv = result["preview"]
        tips = np.asarray(pv["tip"], dtype=float)
        centres = np.asarray(pv["joint_centers"], dtype=float)          # (n, 7, 3), world
        table = np.asarray(pv["table"], dtype=float)
        feasible = bool(result.get("report", {}).get("feasible", True))
        self._path.points = polyline_segments(tips).astype(np.float32)
        self._path.colors = np.asarray(PATH_COLOUR if feasible else PATH_BAD_COLOUR, dtype=np.uint8)
        idx = np.unique(np.linspace(0, len(centres) - 1, min(24, len(centres))).round().astype(int))
        segs = [polyline_segments(np.vstack([[table[i], 0.0, 0.0], centres[i]])) for i in idx]
        self._swept.points = np.concatenate(segs).astype(np.float32)
        self._plan_preview = {"times": np.asarray(pv["times"], dtype=float), "centres": centres, "table": table}
        view = self.state.view
        self._path.visible = view["path"]
        self._swept.visible = view["swept"]

    def _animate(self) -> None:
        if self._play_requested is not None and self._plan_preview is not None:
            self._anim = (time.monotonic(), self._plan_preview)
            self._play_requested = None
        elif self._play_requested is not None and time.monotonic() - self._play_requested > 10.0:
            self._play_requested = None                  # no plan came: forget the request
        if self._anim is None:
            return
        started, pv = self._anim
        t = time.monotonic() - started
        times = pv["times"]
        if t > times[-1] + 1.0:
            self._anim = None
            self._preview.visible = False
            return
        k = int(np.clip(np.searchsorted(times, t), 0, len(times) - 1))
        pts = np.vstack([[pv["table"][k], 0.0, 0.0], pv["centres"][k]])
        self._preview.points = polyline_segments(pts).astype(np.float32)
        self._preview.visible = True

    def _draw_trace(self, tip: np.ndarray, show: bool) -> None:
        """The executed trace follows the measured tip (world, m) while a path job runs."""
        if self._trace_job is not None:
            if not self._trace_points or np.linalg.norm(tip - self._trace_points[-1]) > 5e-4:
                self._trace_points.append(tip)
                del self._trace_points[:-6000]
                if len(self._trace_points) > 1:
                    self._trace.points = polyline_segments(np.array(self._trace_points)).astype(np.float32)
        self._trace.visible = show and len(self._trace_points) > 1

    def _draw_follow(self, view: dict) -> None:
        """The path of the current (or last) follow-the-leader session (from Link_0's proximal end
        at its start to where it has been extended) and its swept backbone (the chain on the path
        every FOLLOW_SWEPT_STEP m of feed, as the body went in), redrawn when the path grows or
        changes."""
        follow = getattr(self.runtime, "follow_teleop", None)
        steered = None if follow is None else (follow.current_path or follow.last_path)
        if steered is None:
            self._follow_path.visible = self._follow_swept.visible = False
            return
        key = (id(steered), round(steered.fed_to, 4), steered.start_table)
        if key != self._follow_drawn:
            self._follow_drawn = key
            start, fed_to = steered.start_table, steered.fed_to
            path = steered.path                          # (a copy: the session goes on extending it)
            s = np.linspace(0.0, path.length, max(2, int(path.length / 0.003)))
            self._follow_path.points = polyline_segments(path.point(s)).astype(np.float32)
            self._follow_swept.points = self._swept_backbones(path, start, fed_to)
        self._follow_path.visible = view["path"]
        self._follow_swept.visible = view["swept"] and steered.fed_to > steered.start_table

    def _swept_backbones(self, path, start: float, fed_to: float) -> np.ndarray:
        """(M, 2, 3) float32 segments: the backbone (Link_0's proximal end, then the joint centres)
        of the chain placed on ``path`` at table positions from ``start`` to ``fed_to`` m."""
        params = self.runtime.params
        tables = np.linspace(start, fed_to, max(2, min(40, int((fed_to - start) / FOLLOW_SWEPT_STEP) + 1)))
        res = follow_the_leader(path, tables, params)
        segs = [polyline_segments(np.vstack([[table, 0.0, 0.0], world_joint_centres(angles, table, params)]))
                for table, angles, bad in zip(tables, res.angles, res.status) if not bad]
        return (np.concatenate(segs) if segs else np.zeros((1, 2, 3))).astype(np.float32)

    def _sync_plan(self, view: dict) -> None:
        """The console's view flags and requests (clear the trace, play the plan) since the last frame."""
        self._path.visible = view["path"] and self._plan_preview is not None
        self._swept.visible = view["swept"] and self._plan_preview is not None
        if self.state.trace_clear != self._trace_clear:
            self._trace_clear = self.state.trace_clear
            self._trace_points = []
            self._trace.visible = False
        if self.state.preview_play != self._preview_play:
            self._preview_play = self.state.preview_play
            self._play_requested = time.monotonic()      # played as soon as there is a plan
