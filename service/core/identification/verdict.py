"""Is an identified model fit for control? A plain verdict from its validation figures, with the reasons
and what to do (issue 25: `lags outside [15, 3]` or `[[3, 0], [0, 0]]` needed docs/identification.md to
decode).

Judged on the held-out data (the last validation; the estimation data when there is none), per output:

- not fit: simulated from the inputs alone, the model's error is more than RATIO_FAIL times what its own
  noise model says it should be (the stationary output noise of its innovations form, C P Cᵀ + Ve): its
  response to the inputs (gains, dynamics) or its account of the disturbances is not the plant's — the MPC
  plans with the first and the predictor corrects with the second; or the residuals correlate with an
  input at CROSS_LAGS_FAIL lags or more (input dynamics the model does not have);
- a reservation: that ratio above RATIO_NOTE, residuals not white (more than WHITE_LAGS_MAX of the lags
  outside the 99 % bound: the predictor is not optimal and the FTCS's tests on that output see coloured
  innovations), residual–input correlation at CROSS_LAGS_NOTE lags or more, or no held-out data. A model
  with reservations may still control well: the closed-loop drill decides.

The ratio, not the fit: a plant whose outputs an unmeasured disturbance dominates (the CSTH's temperature,
the hot-water flow) simulates from its inputs alone with a low fit however right its model is (the
shipped CSTH model: 49.7 % on temperature), and the model says so through its noise model. Measured
(docs/identification.md): 0.99 and 0.97 for the true model of a known system, 4.2 and 5.7 without one of
its inputs' paths, 2.3 with its gains 30 % high; the tutorial's Wood–Berry model 1.26 and 1.15 (fit, with
reservations: its residuals are not white), the shipped CSTH model 0.95 and 1.15 (fit, nothing to add).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import linalg

from apc_common.model import InnovationsModel
from service.core.identification.validation import Validation

RATIO_FAIL = 2.0  # simulation error std / the model's own output noise std
RATIO_NOTE = 1.5
WHITE_LAGS_MAX = 2  # of 25 at a 99 % bound: 0.25 expected by chance
CROSS_LAGS_NOTE = 3  # of 26
CROSS_LAGS_FAIL = 8

ADVICE_NOT_FIT = ("re-run the test longer (--samples), with more amplitude or a longer mean hold (the low "
                  "frequencies carry the gains), check that every input moved and that the columns are the "
                  "right signals; then a longer --horizon, or the other method (--method gobf / subspace)")
ADVICE_RESERVATIONS = ("check it closed loop before serving it: apc simulate --config SERVICE.toml --scenario "
                       "FAULTS.toml (the fault drill of docs/your-plant.md); if the drill fails, identify again as "
                       "for a model that is not fit")


@dataclass(frozen=True)
class Verdict:
    fit: bool
    reasons: tuple[str, ...]  # why not fit (then the reservations too), or the reservations
    advice: str

    @property
    def headline(self) -> str:
        if not self.fit:
            return "not fit for control"
        return "fit for control, with reservations" if self.reasons else "fit for control"

    def text(self) -> str:
        lines = [f"verdict: {self.headline}", *(f"  - {r}" for r in self.reasons)]
        return "\n".join([*lines, f"  then: {self.advice}"] if self.advice else lines)


def noise_std(model: InnovationsModel) -> np.ndarray:
    """Per output, the standard deviation of what the model's innovations form says its output does with
    the inputs held: C P Cᵀ + Ve with P = Φ P Φᵀ + K Ve Kᵀ."""
    p = linalg.solve_discrete_lyapunov(model.phi, model.k @ model.ve @ model.k.T)
    return np.sqrt(np.diag(model.c @ p @ model.c.T + model.ve))


def verdict(model: InnovationsModel, results: list[Validation]) -> Verdict:
    """The verdict on `model` from its validations (the last one held out, if there are two)."""
    v = results[-1]
    held_out = len(results) > 1
    failures, notes = [], [] if held_out else ["no held-out data (--validation-fraction 0): judged on the data "
                                               "it was fitted to"]
    t = v.tests
    ratio = np.asarray(v.simulation_error_std) / noise_std(model)
    # The residuals are tested against every column the model takes: the inputs, then the measured disturbances.
    columns = (*model.input_names, *model.disturbance_names)
    for i, name in enumerate(model.output_names):
        said = (f"{name}: simulated from the inputs alone its error is {ratio[i]:.2f} times what its own noise "
                f"model allows (fit {v.fit_simulation[i]:.1f} %)")
        if ratio[i] > RATIO_FAIL:
            failures.append(f"{said}: its response to the inputs, or its account of the disturbances, is not "
                            "the plant's")
        elif ratio[i] > RATIO_NOTE:
            notes.append(f"{said}: gains or dynamics may be somewhat off")
        for j, lags in enumerate(t.cross_outside[i]):
            cross = (f"{name}: its residuals correlate with {columns[j]} at {lags} of {t.lags + 1} lags: "
                     "input dynamics the model")
            if lags >= CROSS_LAGS_FAIL:
                failures.append(f"{cross} does not have")
            elif lags >= CROSS_LAGS_NOTE:
                notes.append(f"{cross} only approximates (dead times, fast modes)")
        if t.auto_outside[i] > WHITE_LAGS_MAX:
            notes.append(f"{name}: residuals not white ({t.auto_outside[i]} of {t.lags} lags outside ±{t.bound:.3g}, "
                         f"Ljung–Box p {t.ljung_box_p[i]:.2g}): the noise model misses part of the disturbance, so "
                         "the FTCS's tests on it see coloured innovations (more false alarms)")
    if failures:
        return Verdict(False, tuple(failures + notes), ADVICE_NOT_FIT)
    return Verdict(True, tuple(notes), ADVICE_RESERVATIONS if notes else "")
