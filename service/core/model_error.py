"""Deliberately wrong models, for studying the controllers under model error (REPORT.md).

Each function returns the controller's model of a plant that differs from it in one way; the
plant itself is left as it is. Pure functions on `InnovationsModel`.

- `gain_error(model, ratio)`: the plant's gains are `ratio` times the model's (every Markov
  parameter, and so the DC gain, of the model is divided by `ratio`).
- `delay_error(model, samples)`: the plant's inputs act `samples` (±1) later than the model
  believes. +1: the model responds one sample early (Γ → ΦΓ, its first Markov parameter
  dropped); −1: the model carries one extra sample of input delay (a delay state per input).
"""

from __future__ import annotations

import dataclasses

import numpy as np

from apc_common.model import InnovationsModel


def gain_error(model: InnovationsModel, ratio: float) -> InnovationsModel:
    if not ratio > 0:
        raise ValueError(f"ratio: {ratio} must be positive")
    return dataclasses.replace(model, gamma=model.gamma / ratio)


def delay_error(model: InnovationsModel, samples: int) -> InnovationsModel:
    if samples == 1:
        return dataclasses.replace(model, gamma=model.phi @ model.gamma)
    if samples == -1:
        n, m, r = model.n, model.m, model.r
        return dataclasses.replace(
            model,
            phi=np.block([[model.phi, model.gamma], [np.zeros((m, n + m))]]),
            gamma=np.vstack([np.zeros((n, m)), np.eye(m)]),
            c=np.hstack([model.c, np.zeros((r, m))]),
            k=np.vstack([model.k, np.zeros((m, r))]),
        )
    raise ValueError(f"samples: {samples}; only +1 and −1 are modelled")


ERRORS = {
    "plant gain +30 %": lambda model: gain_error(model, 1.3),
    "plant gain −30 %": lambda model: gain_error(model, 0.7),
    "plant delay +1": lambda model: delay_error(model, 1),
    "plant delay −1": lambda model: delay_error(model, -1),
}
