"""The KPIs and the model-quality watch of one supervisor: what a scan records, what it raises, what the
status shows (`status.kpi`, docs/kpi.md).

A scan costs one row (`scan`); a bucket's end a summary and, with `[kpi] snapshots`, a `kpi_snapshot`
event; every `every` scans the watch evaluates. The figures of a window are computed when the status is
asked for. Nothing here is retained: after a restart the windows start again (the event log keeps the
snapshots, and the shift report reads them).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from apc_common.model import InnovationsModel
from service.config.sections import KpiSection
from service.core.monitoring.harris import minimum_variance, output_delays
from service.scan.events import KpiSnapshot
from service.scan.kpi.recorder import Recorder
from service.scan.kpi.status import WINDOWS, KpiStatus, ObjectiveKpi, hour_summary, window_figures
from service.scan.kpi.watch import ModelQualityWatch

if TYPE_CHECKING:
    from service.core.controller import ControlCore, ScanResult
    from service.scan.limits import LimitBook


class Performance:
    def __init__(self, section: KpiSection, model: InnovationsModel, core: ControlCore, period_s: float) -> None:
        self.section, self.model, self.core, self.period_s = section, model, core, period_s
        if section.model_quality.enabled:
            core.ensure_monitor()
        watched = core.watched()
        self._aug = None if watched is None else watched[0]
        ve = model.ve if self._aug is None else self._aug.ve
        self.weight = np.linalg.inv(ve)
        self.model_std = np.sqrt(np.diag(ve))
        delays = output_delays(model)
        for name, d in section.delays.items():
            delays[model.output_names.index(name)] = d
        self.delays = delays
        self.sigma2_mv = minimum_variance(model, delays)
        self.watch = self._new_watch(0)
        self.recorder = Recorder(model.r, model.m, period_s, section.bucket_s,
                                 self.watch.history if self.watch is not None else 0, self.weight,
                                 section.limit_on_fraction, section.limit_off_fraction)
        self._last_y = model.y0.copy()
        self._zeros = np.zeros(model.r)
        self._hour: tuple[int, dict[str, Any]] | None = None  # (closed buckets, the last hour's figures then)
        self._status_key: tuple | None = None
        self._status: dict[str, Any] = {}

    def _new_watch(self, start_row: int) -> ModelQualityWatch | None:
        if not self.section.model_quality.enabled or self._aug is None:
            return None
        aug = self._aug
        return ModelQualityWatch(self.section.model_quality, self.model, aug.phi, aug.k, aug.c, aug.ve, start_row)

    # -- a scan ---------------------------------------------------------------------------------------

    def scan(self, result: ScanResult | None, samples: int, mode: str, setpoints: np.ndarray,
             command: np.ndarray, limits: LimitBook, t_s: float, scan: int) -> list[Any]:
        """Record the scan; the events it raises (model_quality, model_quality_restored, kpi_snapshot)."""
        rec = self.recorder
        rec.clock_s += self.period_s
        watched = self.core.watched()
        if result is None or watched is None:
            yc, ut, e, samples = self._last_y, command, self._zeros, 0
        else:
            yc, ut, e = result.y_compensated, result.u_true, watched[1].last_innovation
            self._last_y = yc
            if watched[0] is not self._aug:  # the guard switched the controller: the watch starts again
                self._aug = watched[0]
                self.watch = self._new_watch(rec.count)
        head = (rec.clock_s, t_s, self.period_s, mode == "auto", mode == "fallback", samples)
        closed = rec.write(np.concatenate((head, yc, setpoints, command, ut, e, limits.low, limits.high,
                                           limits.cv_enabled, limits.mv_in_service)))
        events: list[Any] = []
        watch = self.watch
        if watch is not None and watch.due(rec.count):
            rows = rec.last(watch.history)
            events += watch.close_block(rows, rec.row, rec.count - rows.shape[0], t_s, scan)
        if closed is not None and self.section.snapshots:
            events.append(self._snapshot(mode, t_s, scan))
        return events

    def note(self, events: list[Any]) -> None:
        """Events of a scan or of an operator request: interventions, fallbacks, the watch's marks."""
        self.recorder.note(events)
        if self.watch is not None:
            self.watch.note(events, self.recorder.count, self.period_s)

    def note_overruns(self, total: int) -> None:
        self.recorder.note_overruns(total)

    # -- what it shows --------------------------------------------------------------------------------

    def figures(self, seconds: float | None) -> Any:
        rec, m = self.recorder, self.model
        return window_figures(rec.window(seconds), rec.tally, m.output_names, m.input_names, self.model_std,
                              self.sigma2_mv)

    def status(self, optimizer: dict[str, Any] | None = None) -> dict[str, Any]:
        """`status.kpi`: every window's figures, the watch, and (with an optimizer) its objective. Built once
        per scan (an operator request's audit reads the status twice, a status query once more)."""
        key = (self.recorder.count, self.recorder.noted, len(self.watch.blocks) if self.watch else 0,
               None if not optimizer else (optimizer.get("objective_now"), optimizer.get("objective_at_target")))
        if key != self._status_key:
            self._status_key, self._status = key, self._build_status(optimizer)
        return self._status

    def _build_status(self, optimizer: dict[str, Any] | None) -> dict[str, Any]:
        m = self.model
        objective = None
        if optimizer and optimizer.get("objective_now") is not None and optimizer.get("objective_at_target") \
                is not None:
            now, target = float(optimizer["objective_now"]), float(optimizer["objective_at_target"])
            objective = ObjectiveKpi(now=now, at_target=target, gap=now - target)
        return KpiStatus(
            bucket_s=self.recorder.bucket_s, windows={label: self.figures(s) for label, s in WINDOWS.items()},
            delays=dict(zip(m.output_names, map(int, self.delays), strict=True)),
            minimum_variance=dict(zip(m.output_names, map(float, self.sigma2_mv), strict=True)),
            model_quality=None if self.watch is None else self.watch.status_now, objective=objective,
        ).model_dump()

    def _snapshot(self, mode: str, t_s: float, scan: int) -> KpiSnapshot:
        rec, m = self.recorder, self.model
        rows, row = rec.last(rec.bucket_scans), rec.row
        r = m.r

        def stats(values: np.ndarray, *last: np.ndarray) -> list[list[float | None]]:
            cols = [values.mean(axis=0), values.min(axis=0), values.max(axis=0), *last]
            return [[_finite(c[i]) for c in cols] for i in range(values.shape[1])]

        end = rows[-1]
        cv = stats(rows[:, row["yc"]], end[row["sp"]], end[row["low"]][:r], end[row["high"]][:r])
        mv = stats(rows[:, row["u"]], end[row["low"]][r:], end[row["high"]][r:])
        return KpiSnapshot(
            t_s=t_s, scan=scan, bucket_s=rec.bucket_s, mode=mode,
            cv=dict(zip(m.output_names, cv, strict=True)), mv=dict(zip(m.input_names, mv, strict=True)),
            hour=self._last_hour())

    def _last_hour(self) -> dict[str, Any]:
        """The last hour's figures at the last bucket's end (computed once per bucket)."""
        rec, m = self.recorder, self.model
        if self._hour is None or self._hour[0] != rec.closed:
            t = rec.window(3600.0) - (rec.window(None) - rec.total)  # through the last closed bucket only
            self._hour = (rec.closed, hour_summary(t, rec.tally, m.output_names, m.input_names, self.model_std,
                                                   self.sigma2_mv))
        return self._hour[1]

    def summary(self) -> dict[str, Any] | None:
        """What the operator view's KPI panel shows: the last hour's figures at the last bucket's end and the
        model-quality watch's state (None before the first bucket has ended)."""
        if self.recorder.closed == 0:
            return None
        watch = self.watch
        quality = None if watch is None else {"state": watch.status_now.state, "alarmed": watch.status_now.alarmed}
        return self._last_hour() | {"model_quality": quality}


def _finite(x: float) -> float | None:
    x = float(x)
    return x if np.isfinite(x) else None
