"""Fault signatures of a Kalman predictor, and the state correction they imply (METHOD.md §4.3–4).

For a bias b e_f from scan t, E[e(k)] = b G(k−t) e_f and E[x̂(k|k−1) − x(k)] = b J(k−t) e_f;
`signatures` computes G and J for any predictor (the FDI's own, a controller's augmented one, an
open-loop model), and `state_correction` turns the FDI's `StateCorrection`s into the increment of
such a predictor's state. Pure numerics; derivations in docs/ftcs.md.

- Signatures are in plant time (J(t;t) = 0): a sensor bias from scan t shows in e(t); an
  actuator bias on the command applied over (t−1, t] first shows in e(t) too, because
  G_u(0) = 0 (`FIRST_VISIBLE_AGE`). The onset scan t is the first innovation that shows the
  fault, so over an isolation window of L innovations the actuator hypothesis uses G_u(1..L)
  and its state correction has age L (sensor and disturbance: G(0..L−1), age L−1).
- Disturbance: a step b e_i in the innovation, entering the state through K and the output
  through I. Then x̂ − x obeys δ(k+1) = (Φ − KC) δ(k) with δ(t) = 0: J_d ≡ 0, G_d ≡ I (a
  permanent mean shift; the sensor's G_y = I − C J_y decays as the predictor absorbs the bias).
  The FDI's predictor state stays right, so a disturbance has no state correction.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from service.core.ftcs.locations import FAULT_TYPES, FaultType, Location


def signatures(
    phi: np.ndarray, gamma: np.ndarray, c: np.ndarray, k: np.ndarray, horizon: int, kind: FaultType,
    disturbance_gain: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Fault signatures G (horizon+1, r, dim) and J (horizon+1, n, dim) of a predictor with gain k.

    For a bias b e_f starting at t, a predictor x̂(k+1) = Φ x̂ + Γ u + K (y − C x̂) sees
    E[e(k)] − e_nofault(k) = b G(k−t) e_f and x̂(k) − x̂_nofault-aligned = b J(k−t) e_f:

        sensor:      G = I − C J,  J(s+1) = Φ J + K G          (y biased)
        actuator:    G = −C J,     J(s+1) = Φ J + K G − Γ      (plant input biased)
        disturbance: G = I − C J,  J(s+1) = Φ J + K G − Kd     (innovation shifted, entering via Kd and I)

    with J(0) = 0; dim is r, m, r. Works for any (Φa, Γa, Ca, Ka), e.g. a controller's
    augmented predictor or an open-loop model (k = 0), whose J corrects its own state.
    Kd (`disturbance_gain`, default k) is the plant's K in that predictor's state
    coordinates; for the model's own predictor Kd = K and J_d ≡ 0.
    """
    phi, gamma, c, k = (np.asarray(a, dtype=float) for a in (phi, gamma, c, k))
    n, r = phi.shape[0], c.shape[0]
    if kind == "actuator":
        dim, direct, forcing = gamma.shape[1], np.zeros((r, gamma.shape[1])), -gamma
    elif kind == "sensor":
        dim, direct, forcing = r, np.eye(r), np.zeros((n, r))
    elif kind == "disturbance":
        dim, direct = r, np.eye(r)
        forcing = -(k if disturbance_gain is None else np.asarray(disturbance_gain, dtype=float))
    else:
        raise ValueError(f"kind: {kind!r} is not one of {FAULT_TYPES}")
    if horizon < 0:
        raise ValueError(f"horizon: must be ≥ 0, got {horizon}")
    G = np.empty((horizon + 1, r, dim))
    J = np.empty((horizon + 1, n, dim))
    j = np.zeros((n, dim))
    for s in range(horizon + 1):
        J[s] = j
        G[s] = direct - c @ j
        j = phi @ j + k @ G[s] + forcing
    return G, J


# Age of a fault's first visible innovation: an actuator bias on the command applied over (t−1, t]
# first shows in e(t) with G_u(1), as G_u(0) = 0; a sensor bias or a disturbance with G(0).
FIRST_VISIBLE_AGE: dict[FaultType, int] = {"sensor": 0, "actuator": 1, "disturbance": 0}


@dataclass(frozen=True)
class StateCorrection:
    """Correct a predictor for the isolation delay: x̂ += −magnitude · J[age][:, index] of `kind`."""

    location: Location
    index: int
    magnitude: float
    age: int


def state_correction(
    corrections: list[StateCorrection], j_sensor: np.ndarray, j_actuator: np.ndarray
) -> np.ndarray:
    """The state increment dx = −Σ b̂ J_f(age) e_f for a predictor whose signatures are
    j_sensor, j_actuator (from `signatures`, horizon ≥ signature_horizon(N))."""
    j_of_kind = {"sensor": j_sensor, "actuator": j_actuator}
    dx = np.zeros(j_sensor.shape[1])
    for corr in corrections:
        j = j_of_kind.get(corr.location.type)
        if j is None:
            raise ValueError(f"state correction: {corr.location.type!r} ({corr.location.signal}) has no J "
                             "here; only sensor and actuator biases correct a predictor's state")
        dx -= corr.magnitude * j[corr.age][:, corr.index]
    return dx
