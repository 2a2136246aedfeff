"""Kalman predictors: the innovations model's own, and the augmented ones for offset-free MPC.

The controller's estimator is a one-step predictor x̂a(k|k−1) of the augmented model

    xa = [x; d],  Φa = [[Φ, Bd], [0, I]],  Γa = [Γ; 0],  Ca = [C, Cd]

where d holds the artificial disturbance states of the chosen formulation
(METHOD.md §2):

    cmpc     Bd = 0, Cd = I; the deterministic part runs open loop and d is the
             constant output bias y(k) − C x̂(k): the gain is Ka = [0; I] (DMC).
    ssmpc-a  Bd = 0, Cd = I, Qd = Qη (output bias), Ka from the Riccati equation.
    ssmpc-b  Bd = Γ, Cd = 0, Qd = Qβ (input bias),  Ka from the Riccati equation.
    ssmpc-c  Bd = K, Cd = I, Qd = Qη (innovation bias, Ricker's form).

The Riccati equation uses the innovations model's noise: R1a = blkdiag(K Ve Kᵀ, Qd),
R12a = [K Ve; 0], R2a = Ve.

A model with measured disturbances v (feedforward, `InnovationsModel.gamma_d`) appends nv states that hold
v: Φa gains [Γd; 0] into the plant states and I on them, Ca and Ka nothing, so every predictor and the MPC's
free response Ψ z carry v held over the horizon; the scan sets them to the reading before `innovate`
(`set_measured`), and a bad reading simply leaves them at the last good value.

A scan splits the predictor update in two so that the MPC can sit in between:
`innovate(y)` gives e(k) and z = Φa x̂a(k|k−1) + Ka e(k) (the prediction without
this scan's input), `commit(z, u)` stores x̂a(k+1|k) = z + Γa u once the applied
input is known. Both work on preallocated vectors only.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from enum import StrEnum

import numpy as np
import scipy.linalg as sla

from apc_common.model import InnovationsModel, spectral_radius


class Formulation(StrEnum):
    CMPC = "cmpc"
    SSMPC_A = "ssmpc-a"
    SSMPC_B = "ssmpc-b"
    SSMPC_C = "ssmpc-c"


class AugmentationError(ValueError):
    """The disturbance augmentation cannot be estimated from the outputs."""


def kalman_gain(
    phi: np.ndarray, c: np.ndarray, r1: np.ndarray, r2: np.ndarray, r12: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Steady-state one-step predictor gain with correlated noise.

    Returns (K, P, Ve_pred) for x(k+1) = Φ x + w, y = C x + v, cov(w) = R1,
    cov(v) = R2, cov(w, v) = R12 (METHOD.md §1).
    """
    n = phi.shape[0]
    p = sla.solve_discrete_are(phi.T, c.T, r1, r2, s=r12, e=np.eye(n))
    ve_pred = c @ p @ c.T + r2
    k = np.linalg.solve(ve_pred.T, (phi @ p @ c.T + r12).T).T
    return k, p, ve_pred


@dataclass(frozen=True)
class AugmentedModel:
    """Φa, Γa, Ca, Ka of one formulation; `n` plant states, then `nd` disturbance states."""

    formulation: Formulation | None  # None: the innovations model's own predictor
    phi: np.ndarray
    gamma: np.ndarray
    c: np.ndarray
    k: np.ndarray
    n: int
    nd: int
    bd: np.ndarray  # (n × (nd + nv)): the artificial disturbances' and then the measured ones' (Γd)
    cd: np.ndarray  # (r × (nd + nv)): the measured ones' columns 0
    # Steady-state covariance of the innovation e(k) = y − Ca x̂a(k|k−1) when the model fits the plant;
    # None for CMPC, whose DMC gain is no Kalman gain (its innovation is not white).
    ve: np.ndarray | None = None
    nv: int = 0  # measured-disturbance states (last), set from the readings each scan

    @property
    def na(self) -> int:
        return self.n + self.nd + self.nv

    @property
    def measured(self) -> slice:
        """The measured-disturbance states of x̂a."""
        return slice(self.n + self.nd, self.na)


def steady_state_gains(aug: AugmentedModel) -> tuple[np.ndarray, np.ndarray]:
    """(G, Gd): the steady state under constant inputs u and disturbance states d is y = G u + Gd d,
    G = C (I − Φ)⁻¹ Γ, Gd = C (I − Φ)⁻¹ Bd + Cd (the plant part of Φ is stable)."""
    n = aug.n
    inv = np.linalg.inv(np.eye(n) - aug.phi[:n, :n])
    c = aug.c[:, :n]
    return c @ inv @ aug.gamma[:n], c @ inv @ aug.bd + aug.cd


# Paper default for Qβ and Qη (× I); the paper used Qβ = 1e-5 I on the CSTH.
DEFAULT_Q_DISTURBANCE = 1e-4


def innovations_predictor(model: InnovationsModel) -> AugmentedModel:
    """The innovations model's own Kalman predictor (no disturbance states): gain K."""
    empty = np.zeros((model.n, 0))
    return with_measured(AugmentedModel(None, model.phi, model.gamma, model.c, model.k, model.n, 0, empty,
                                        np.zeros((model.r, 0)), model.ve), model)


def with_measured(aug: AugmentedModel, model: InnovationsModel) -> AugmentedModel:
    """`aug` with the model's measured disturbances appended as held states (none: `aug` itself)."""
    nv = model.nv
    if not nv:
        return aug
    na, r = aug.na, aug.c.shape[0]
    gd = np.vstack([model.disturbance_gain, np.zeros((aug.nd, nv))])
    phi = np.block([[aug.phi, gd], [np.zeros((nv, na)), np.eye(nv)]])
    return replace(aug, phi=phi, gamma=np.vstack([aug.gamma, np.zeros((nv, aug.gamma.shape[1]))]),
                   c=np.hstack([aug.c, np.zeros((r, nv))]), k=np.vstack([aug.k, np.zeros((nv, r))]),
                   bd=np.hstack([aug.bd, model.disturbance_gain]), cd=np.hstack([aug.cd, np.zeros((r, nv))]), nv=nv)


def augment(
    model: InnovationsModel, formulation: Formulation | str, q_disturbance: float | np.ndarray | None = None
) -> AugmentedModel:
    """Build the augmented predictor of a formulation (raises AugmentationError if not detectable).

    `q_disturbance` is Qβ (ssmpc-b) or Qη (ssmpc-a, ssmpc-c): a scalar times I, a
    vector for the diagonal, or a full matrix. It is unused by cmpc.
    """
    formulation = Formulation(formulation)
    phi, gamma, c, k, ve = model.phi, model.gamma, model.c, model.k, model.ve
    n, m, r = model.n, model.m, model.r
    if formulation is Formulation.SSMPC_B:
        bd, cd = gamma, np.zeros((r, m))
    elif formulation is Formulation.SSMPC_C:
        bd, cd = k, np.eye(r)
    else:  # cmpc and ssmpc-a: output bias
        bd, cd = np.zeros((n, r)), np.eye(r)
    nd = bd.shape[1]
    if nd > r:
        raise AugmentationError(
            f"{formulation.value}: {nd} disturbance states but only {r} outputs; "
            "the artificial disturbances are not observable (need s + t ≤ r)"
        )
    # Detectability of integrating disturbances: rank [[I − Φ, −Bd], [C, Cd]] = n + nd.
    test = np.block([[np.eye(n) - phi, -bd], [c, cd]])
    rank = np.linalg.matrix_rank(test)
    if rank < n + nd:
        raise AugmentationError(
            f"{formulation.value}: augmented model not detectable: rank [[I−Φ, −Bd], [C, Cd]] = {rank} "
            f"< n + nd = {n + nd} (a disturbance direction cannot be told apart from the plant states)"
        )
    phi_a = np.block([[phi, bd], [np.zeros((nd, n)), np.eye(nd)]])
    gamma_a = np.vstack([gamma, np.zeros((nd, m))])
    c_a = np.hstack([c, cd])
    ve_a = None
    if formulation is Formulation.CMPC:
        k_a = np.vstack([np.zeros((n, r)), np.eye(r)])
    else:
        q = np.asarray(DEFAULT_Q_DISTURBANCE if q_disturbance is None else q_disturbance, dtype=float)
        qd = q * np.eye(nd) if q.ndim == 0 else (np.diag(q) if q.ndim == 1 else q)
        if qd.shape != (nd, nd) or np.min(np.linalg.eigvalsh(qd)) <= 0:
            raise AugmentationError(f"{formulation.value}: disturbance covariance must be {nd}×{nd} positive")
        r1a = sla.block_diag(k @ ve @ k.T, qd)
        r12a = np.vstack([k @ ve, np.zeros((nd, r))])
        try:
            k_a, _, ve_a = kalman_gain(phi_a, c_a, r1a, ve, r12a)
        except (np.linalg.LinAlgError, ValueError) as err:
            raise AugmentationError(f"{formulation.value}: augmented Riccati equation has no solution: {err}") from None
        rho = spectral_radius(phi_a - k_a @ c_a)
        if rho >= 1.0:
            raise AugmentationError(f"{formulation.value}: augmented predictor unstable (ρ = {rho:.6g})")
    return with_measured(AugmentedModel(formulation, phi_a, gamma_a, c_a, k_a, n, nd, bd, cd, ve_a), model)


def has_nan(a: np.ndarray) -> bool:
    """Whether a small vector holds a NaN: once per scan per vector, so the cheapest test (the sum of a
    Python list, 0.2 µs for two entries, against 1.7 µs for np.isnan(a).any(); ±inf together count too)."""
    return math.isnan(sum(a.tolist()))


class Predictor:
    """The steady-state one-step predictor of an AugmentedModel, on preallocated vectors."""

    def __init__(self, aug: AugmentedModel) -> None:
        self.aug = aug
        self.x = np.zeros(aug.na)  # x̂a(k|k−1)
        self._e = np.zeros(aug.c.shape[0])
        self._z = np.zeros(aug.na)
        self._tmp = np.zeros(aug.na)

    def innovate(self, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """e(k) = y − Ca x̂a(k|k−1) and z = Φa x̂a + Ka e. An output not measured this scan (NaN: a bad
        reading) gives no innovation: the predictor rides on its prediction there. Returned arrays are
        reused next scan."""
        aug = self.aug
        np.dot(aug.c, self.x, out=self._e)
        np.subtract(y, self._e, out=self._e)
        if has_nan(self._e):
            self._e[np.isnan(self._e)] = 0.0
        np.dot(aug.phi, self.x, out=self._z)
        np.dot(aug.k, self._e, out=self._tmp)
        self._z += self._tmp
        return self._e, self._z

    @property
    def last_innovation(self) -> np.ndarray:
        """e(k) of the last `innovate` (the array is reused next scan)."""
        return self._e

    def commit(self, z: np.ndarray, u: np.ndarray) -> None:
        """x̂a(k+1|k) = z + Γa u, with u the input the plant actually received."""
        np.dot(self.aug.gamma, u, out=self.x)
        self.x += z

    def set_measured(self, v: np.ndarray, good: np.ndarray | None = None) -> None:
        """The measured disturbances (deviations) read this scan, before `innovate`; `good` (mask): only
        those entries, the others held at their last good value."""
        held = self.x[self.aug.measured]
        if good is None:
            held[:] = v
        else:
            held[good] = v[good]

    def correct(self, dx: np.ndarray) -> None:
        """Add a state correction (FTCS accommodation of a late-isolated fault)."""
        self.x += dx

    @property
    def disturbance(self) -> np.ndarray:
        return self.x[self.aug.n :]
