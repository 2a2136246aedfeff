"""What a scan of the control core knows besides the measured outputs (`Known`): the measured disturbances'
readings, held at the last good one when bad, set on every predictor; a setpoint trajectory and a
disturbance forecast, turned into the MPC's `Preview` (service.core.preview). `ControlCore`
(service.core.controller) is built on `KnownInputs`."""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from service.core.preview import ForecastMap, Preview, reference_shift

if TYPE_CHECKING:
    from apc_common.model import InnovationsModel
    from service.core.mpc import MpcProblem


_NONE_READ = np.zeros(0, dtype=bool)


@dataclass(frozen=True)
class Known:
    """What a scan knows besides the measured outputs, absolute units: the measured disturbances' readings
    (nv; NaN: bad, the last good one held), a setpoint trajectory r(k+1 … k+p) (p × r) and a forecast of
    the disturbances v(k+1 …) (rows × nv, NaN or missing rows: held at the reading)."""

    disturbances: np.ndarray | None = None
    setpoints: np.ndarray | None = None
    forecast: np.ndarray | None = None


class KnownInputs:
    """The measured disturbances in force and the preview of a scan."""

    model: InnovationsModel
    problem: MpcProblem
    _v: np.ndarray
    _forecasts: ForecastMap | None
    _stepped: list[Any]

    def _read(self, readings: np.ndarray, good: np.ndarray) -> None:
        """This scan's good disturbance readings, in force over the step that follows (bad ones held)."""
        v_dev = readings - self.model.disturbance_point
        self._v[good] = v_dev[good]
        for t in self._stepped:
            t.predictor.set_measured(self._v)

    def _good_readings(self, readings: np.ndarray | None) -> np.ndarray:
        """Which measured disturbances have a good reading this scan (None: none read, all held); a model
        without any gets one empty array, kept (every scan of most controllers)."""
        if readings is None or not self.model.nv:
            return _NONE_READ if not self.model.nv else np.zeros(self.model.nv, dtype=bool)
        return np.isfinite(np.asarray(readings, dtype=float))

    def _preview(self, known: Known, r_dev: np.ndarray) -> Preview | None:
        """The setpoint trajectory's and the forecast's effect over the horizon (None: neither given)."""
        if known.setpoints is None and known.forecast is None:
            return None
        model, p = self.model, self.problem.p
        shift = np.zeros((p, model.r))
        if known.setpoints is not None:
            shift += reference_shift(np.asarray(known.setpoints, dtype=float)[:p] - model.y0, r_dev,
                                     self.problem.alpha)
        free = None
        if known.forecast is not None and model.nv:
            self._forecasts = self._forecasts or ForecastMap(model, p)
            rows = np.tile(self._v, (p, 1))  # held beyond the forecast and where it has no value
            given = np.asarray(known.forecast, dtype=float)[:p] - model.disturbance_point
            rows[: len(given)] = np.where(np.isfinite(given), given, self._v)
            free = self._forecasts.response(rows, self._v)
            shift -= free
        return Preview(shift, free)
