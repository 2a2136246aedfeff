"""Innovations-form state-space model: the file schema, its checks, load and save.

    x(k+1) = Φ x(k) + Γ u(k) + Γd v(k) + K e(k)
    y(k)   = C x(k) + e(k),          e white, covariance Ve

u are the manipulated inputs; v, optional, the measured disturbances (feedforward: known, like u, but
not manipulated; `gamma_d`, `d0`, `disturbance_names`, all three or none, so files without them load
as before). Everything is in deviation variables about the operating point (u0, d0, y0). The model
file is JSON; `ModelFile` is its pydantic schema and `InnovationsModel` the immutable
array form the numeric core uses. This module owns no I/O beyond `load`/`save`.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from apc_common.errors import describe

# Spectral radius at or above this is "not stable" for the checks below.
STABILITY_MARGIN = 1.0 - 1e-9


# The optional fields of a model with measured disturbances (feedforward).
DISTURBANCE_FIELDS = ("gamma_d", "d0", "disturbance_names", "disturbance_units")


class ModelFileError(ValueError):
    """A model file that cannot be used; the message names the field and the problem."""


def spectral_radius(a: np.ndarray) -> float:
    return float(np.max(np.abs(np.linalg.eigvals(a)))) if a.size else 0.0


class ModelFile(BaseModel):
    """The JSON schema of a model file (matrices as lists of rows)."""

    model_config = ConfigDict(extra="forbid")

    format: str = Field("innovations-model/1", pattern=r"^innovations-model/1$")
    phi: list[list[float]]
    gamma: list[list[float]]
    c: list[list[float]]
    k: list[list[float]]
    ve: list[list[float]]
    sample_time_s: float = Field(gt=0)
    u0: list[float]
    y0: list[float]
    input_names: list[str]
    output_names: list[str]
    input_units: list[str] | None = None
    output_units: list[str] | None = None
    provenance: dict[str, Any] = Field(default_factory=dict)
    # Measured disturbances (optional; all three or none): Γd (n × nv), the operating point d0, the names.
    gamma_d: list[list[float]] | None = None
    d0: list[float] | None = None
    disturbance_names: list[str] | None = None
    disturbance_units: list[str] | None = None

    def plain(self) -> dict[str, Any]:
        """The file's fields, without the measured-disturbance ones when it has none (a model without
        measured disturbances is written, and fingerprinted, exactly as before they existed)."""
        return self.model_dump(exclude=set(DISTURBANCE_FIELDS) if self.gamma_d is None else None)

    @model_validator(mode="after")
    def _check_disturbances(self) -> ModelFile:
        given = [name for name in DISTURBANCE_FIELDS[:3] if getattr(self, name) is not None]
        if not given:
            if self.disturbance_units is not None:
                raise ValueError("disturbance_units: given without gamma_d, d0 and disturbance_names")
            return self
        if len(given) < 3:
            missing = [n for n in DISTURBANCE_FIELDS[:3] if n not in given]
            raise ValueError(f"{', '.join(missing)}: required with {', '.join(given)} (measured disturbances)")
        rows = self.gamma_d or []
        if any(len(row) != len(rows[0]) for row in rows):
            raise ValueError("gamma_d: must be a rectangular matrix (list of equal-length rows)")
        gd = np.asarray(rows, dtype=float).reshape(len(rows), len(rows[0]) if rows else 0)
        n, nv = len(self.phi), len(self.disturbance_names or [])
        if gd.shape != (n, nv) or nv == 0:
            raise ValueError(f"gamma_d: shape {gd.shape}, expected ({n}, {nv}) (n states × disturbance_names)")
        if not np.all(np.isfinite(gd)) or len(self.d0 or []) != nv or not np.all(np.isfinite(self.d0 or [])):
            raise ValueError(f"gamma_d/d0: must be finite, d0 {nv} numbers")
        names = self.disturbance_names or []
        if len(set(names)) != nv or set(names) & set(self.input_names + self.output_names):
            raise ValueError("disturbance_names: names must be unique and differ from the inputs and outputs")
        if self.disturbance_units is not None and len(self.disturbance_units) != nv:
            raise ValueError(f"disturbance_units: {len(self.disturbance_units)} entries, expected {nv}")
        return self

    @model_validator(mode="after")
    def _check(self) -> ModelFile:
        def mat(name: str) -> np.ndarray:
            rows = getattr(self, name)
            if not rows or any(len(r) != len(rows[0]) for r in rows):
                raise ValueError(f"{name}: must be a non-empty rectangular matrix (list of equal-length rows)")
            a = np.asarray(rows, dtype=float)
            if not np.all(np.isfinite(a)):
                raise ValueError(f"{name}: contains NaN or infinite entries")
            return a

        phi, gamma, c, k, ve = (mat(n) for n in ("phi", "gamma", "c", "k", "ve"))
        n = phi.shape[0]
        m = gamma.shape[1]
        r = c.shape[0]
        expected = {"phi": (n, n), "gamma": (n, m), "c": (r, n), "k": (n, r), "ve": (r, r)}
        for name, arr in zip(expected, (phi, gamma, c, k, ve), strict=True):
            if arr.shape != expected[name]:
                raise ValueError(f"{name}: shape {arr.shape}, expected {expected[name]} (n={n}, m={m}, r={r})")
        for name, vec, size in (("u0", self.u0, m), ("y0", self.y0, r)):
            if len(vec) != size or not np.all(np.isfinite(vec)):
                raise ValueError(f"{name}: must be {size} finite numbers, got {vec}")
        for name, names, size in (
            ("input_names", self.input_names, m),
            ("output_names", self.output_names, r),
            ("input_units", self.input_units, m),
            ("output_units", self.output_units, r),
        ):
            if names is not None and len(names) != size:
                raise ValueError(f"{name}: {len(names)} entries, expected {size}")
        if len(set(self.input_names)) != m or len(set(self.output_names)) != r:
            raise ValueError("input_names/output_names: names must be unique")
        if not np.allclose(ve, ve.T, rtol=1e-10, atol=1e-14):
            raise ValueError("ve: innovation covariance must be symmetric")
        if np.min(np.linalg.eigvalsh(0.5 * (ve + ve.T))) <= 0:
            raise ValueError("ve: innovation covariance must be positive definite")
        rho = spectral_radius(phi)
        if rho >= STABILITY_MARGIN:
            raise ValueError(
                f"phi: spectral radius {rho:.6g} >= 1; the method assumes an open-loop stable model "
                "(stabilise integrating or slow modes by feedback before identification)"
            )
        rho_p = spectral_radius(phi - k @ c)
        if rho_p >= STABILITY_MARGIN:
            raise ValueError(f"k: predictor Φ − KC has spectral radius {rho_p:.6g} >= 1 (unstable predictor)")
        return self


@dataclass(frozen=True)
class InnovationsModel:
    """Array form of a validated model. Build with `from_file`, `load` or `from_arrays`."""

    phi: np.ndarray
    gamma: np.ndarray
    c: np.ndarray
    k: np.ndarray
    ve: np.ndarray
    sample_time_s: float
    u0: np.ndarray
    y0: np.ndarray
    input_names: tuple[str, ...]
    output_names: tuple[str, ...]
    input_units: tuple[str, ...] | None = None
    output_units: tuple[str, ...] | None = None
    provenance: dict[str, Any] = field(default_factory=dict)
    gamma_d: np.ndarray | None = None  # None: no measured disturbances (an (n × 0) Γd in `disturbance_gain`)
    d0: np.ndarray | None = None
    disturbance_names: tuple[str, ...] = ()
    disturbance_units: tuple[str, ...] | None = None

    @property
    def nv(self) -> int:
        """Measured disturbances (feedforward inputs)."""
        return len(self.disturbance_names)

    @property
    def disturbance_gain(self) -> np.ndarray:
        """Γd (n × nv; n × 0 without measured disturbances)."""
        return np.zeros((self.n, 0)) if self.gamma_d is None else self.gamma_d

    @property
    def disturbance_point(self) -> np.ndarray:
        """d0, the measured disturbances' operating point (empty without them)."""
        return np.zeros(0) if self.d0 is None else self.d0

    def with_disturbances_as_inputs(self) -> InnovationsModel:
        """The same system with the measured disturbances as further inputs after the manipulated ones
        (Γ ← [Γ Γd], u0 ← [u0; d0]): what a predictor that knows them, like the FDI's, runs on."""
        if not self.nv:
            return self
        units = self.input_units + (self.disturbance_units or ("",) * self.nv) if self.input_units else None
        return replace(self, gamma=np.hstack([self.gamma, self.disturbance_gain]),
                       u0=np.concatenate([self.u0, self.disturbance_point]),
                       input_names=self.input_names + self.disturbance_names, input_units=units,
                       gamma_d=None, d0=None, disturbance_names=(), disturbance_units=None)

    @property
    def n(self) -> int:
        return self.phi.shape[0]

    @property
    def m(self) -> int:
        return self.gamma.shape[1]

    @property
    def r(self) -> int:
        return self.c.shape[0]

    @classmethod
    def from_file(cls, f: ModelFile) -> InnovationsModel:
        arr = lambda x: np.asarray(x, dtype=float)  # noqa: E731
        return cls(
            phi=arr(f.phi), gamma=arr(f.gamma), c=arr(f.c), k=arr(f.k), ve=arr(f.ve),
            sample_time_s=f.sample_time_s, u0=arr(f.u0), y0=arr(f.y0),
            input_names=tuple(f.input_names), output_names=tuple(f.output_names),
            input_units=tuple(f.input_units) if f.input_units else None,
            output_units=tuple(f.output_units) if f.output_units else None,
            provenance=dict(f.provenance),
            gamma_d=None if f.gamma_d is None else arr(f.gamma_d), d0=None if f.d0 is None else arr(f.d0),
            disturbance_names=tuple(f.disturbance_names or ()),
            disturbance_units=tuple(f.disturbance_units) if f.disturbance_units else None,
        )

    @classmethod
    def from_arrays(
        cls,
        phi: np.ndarray,
        gamma: np.ndarray,
        c: np.ndarray,
        k: np.ndarray,
        ve: np.ndarray,
        sample_time_s: float = 1.0,
        u0: np.ndarray | None = None,
        y0: np.ndarray | None = None,
        input_names: list[str] | None = None,
        output_names: list[str] | None = None,
        **kwargs: Any,
    ) -> InnovationsModel:
        """Validate arrays through the same schema as a file (raises ModelFileError)."""
        m, r = np.shape(gamma)[1], np.shape(c)[0]
        data = {
            "phi": np.asarray(phi).tolist(), "gamma": np.asarray(gamma).tolist(),
            "c": np.asarray(c).tolist(), "k": np.asarray(k).tolist(), "ve": np.asarray(ve).tolist(),
            "sample_time_s": sample_time_s,
            "u0": np.zeros(m).tolist() if u0 is None else np.asarray(u0, dtype=float).tolist(),
            "y0": np.zeros(r).tolist() if y0 is None else np.asarray(y0, dtype=float).tolist(),
            "input_names": input_names or [f"u{i + 1}" for i in range(m)],
            "output_names": output_names or [f"y{i + 1}" for i in range(r)],
            **kwargs,
        }
        return cls.from_file(validate(data))

    def to_file(self) -> ModelFile:
        return ModelFile(
            phi=self.phi.tolist(), gamma=self.gamma.tolist(), c=self.c.tolist(), k=self.k.tolist(),
            ve=self.ve.tolist(), sample_time_s=self.sample_time_s, u0=self.u0.tolist(), y0=self.y0.tolist(),
            input_names=list(self.input_names), output_names=list(self.output_names),
            input_units=list(self.input_units) if self.input_units else None,
            output_units=list(self.output_units) if self.output_units else None,
            provenance=self.provenance,
            gamma_d=None if self.gamma_d is None else self.gamma_d.tolist(),
            d0=None if self.d0 is None else self.d0.tolist(),
            disturbance_names=list(self.disturbance_names) if self.nv else None,
            disturbance_units=list(self.disturbance_units) if self.disturbance_units else None,
        )


def validate(data: dict[str, Any]) -> ModelFile:
    try:
        return ModelFile.model_validate(data)
    except ValidationError as err:
        raise ModelFileError(f"invalid model: {describe(err)}") from None


def load(path: str | Path) -> InnovationsModel:
    """Load and check a model file; raises ModelFileError naming the file, field and problem."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise ModelFileError(f"{path}: cannot read model file: {err}") from None
    if not isinstance(data, dict):
        raise ModelFileError(f"{path}: a model file is a JSON object")
    try:
        return InnovationsModel.from_file(validate(data))
    except ModelFileError as err:
        raise ModelFileError(f"{path}: {err}") from None


def save(model: InnovationsModel, path: str | Path) -> None:
    """Write the model as JSON; floats are written with repr, so load(save(m)) == m exactly."""
    Path(path).write_text(json.dumps(model.to_file().plain(), indent=1) + "\n")
