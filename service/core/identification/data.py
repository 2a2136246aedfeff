"""Identification data sets: the array form, CSV/NPZ loading and the checks on them.

A data file has a time column `time` (seconds, uniformly spaced) and one column per
named signal. CSV: a header row with the column names, then numbers. NPZ: one 1-D
array per name. Every problem is raised as `DataError` naming the file, the column and
what is wrong.
"""

from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path

import numpy as np


class DataError(ValueError):
    """Data that cannot be used for identification; the message says which and why."""


@dataclass(frozen=True)
class Dataset:
    """Uniformly sampled input/output records in engineering units (not deviations)."""

    u: np.ndarray  # (N, m)
    y: np.ndarray  # (N, r)
    sample_time_s: float
    input_names: tuple[str, ...]
    output_names: tuple[str, ...]
    source: str = ""

    @property
    def n_samples(self) -> int:
        return self.u.shape[0]

    def split(self, fraction: float) -> tuple[Dataset, Dataset]:
        """Estimation part (first `fraction`) and held-out validation part (the rest)."""
        cut = round(fraction * self.n_samples)
        part = lambda a, b, tag: Dataset(  # noqa: E731
            self.u[a:b], self.y[a:b], self.sample_time_s, self.input_names, self.output_names,
            f"{self.source}[{tag}]",
        )
        return part(0, cut, f"0:{cut}"), part(cut, self.n_samples, f"{cut}:{self.n_samples}")


def check_length(data: Dataset, required: int, why: str) -> None:
    """Refuse data shorter than `required` samples, saying what needed them."""
    if data.n_samples < required:
        raise DataError(
            f"{data.source or 'data'}: {data.n_samples} samples, too short: {why} needs at least {required}"
        )


def _columns_from_csv(path: Path) -> dict[str, np.ndarray]:
    with path.open(newline="") as fh:
        rows = list(csv.reader(fh))
    if not rows:
        raise DataError(f"{path}: empty file (expected a header row of column names)")
    header = [h.strip() for h in rows[0]]
    values = np.full((len(rows) - 1, len(header)), np.nan)
    for i, row in enumerate(rows[1:]):
        if len(row) != len(header):
            raise DataError(f"{path}: line {i + 2} has {len(row)} fields, the header has {len(header)}")
        for j, cell in enumerate(row):
            try:
                values[i, j] = float(cell)
            except ValueError:
                raise DataError(
                    f"{path}: column '{header[j]}', line {i + 2}: not a number: {cell!r}"
                ) from None
    return {name: values[:, j] for j, name in enumerate(header)}


def _columns_from_npz(path: Path) -> dict[str, np.ndarray]:
    with np.load(path, allow_pickle=False) as npz:
        cols = {name: np.asarray(npz[name], dtype=float) for name in npz.files}
    for name, col in cols.items():
        if col.ndim != 1:
            raise DataError(f"{path}: array '{name}' has shape {col.shape}, expected one dimension")
    return cols


def load(path: str | Path, input_names: list[str], output_names: list[str]) -> Dataset:
    """Read a CSV or NPZ data file and check it (columns present, finite, uniform time)."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: no such data file")
    try:
        cols = _columns_from_npz(path) if path.suffix == ".npz" else _columns_from_csv(path)
    except (OSError, ValueError) as err:
        if isinstance(err, DataError):
            raise
        raise DataError(f"{path}: cannot read data file: {err}") from None
    wanted = ["time", *input_names, *output_names]
    missing = [c for c in wanted if c not in cols]
    if missing:
        raise DataError(f"{path}: missing column(s) {missing}; the file has {sorted(cols)}")
    lengths = {len(cols[c]) for c in wanted}
    if len(lengths) != 1:
        raise DataError(f"{path}: columns have different lengths {sorted(lengths)}")
    for c in wanted:
        bad = np.flatnonzero(~np.isfinite(cols[c]))
        if bad.size:
            raise DataError(
                f"{path}: column '{c}' has {bad.size} NaN/infinite value(s), first at row {bad[0]}"
            )
    t = cols["time"]
    if t.size < 2:
        raise DataError(f"{path}: {t.size} samples, too short for identification")
    dt = np.diff(t)
    ts = float(np.median(dt))
    if ts <= 0 or np.max(np.abs(dt - ts)) > 1e-6 * max(ts, 1.0):
        raise DataError(
            f"{path}: column 'time' is not uniformly increasing (steps {dt.min():g} … {dt.max():g} s)"
        )
    return Dataset(
        u=np.column_stack([cols[c] for c in input_names]),
        y=np.column_stack([cols[c] for c in output_names]),
        sample_time_s=ts,
        input_names=tuple(input_names),
        output_names=tuple(output_names),
        source=str(path),
    )


def save(data: Dataset, path: str | Path) -> None:
    """Write a data set as CSV (by suffix .csv) or NPZ, in the format `load` reads."""
    path = Path(path)
    t = np.arange(data.n_samples) * data.sample_time_s
    names = ["time", *data.input_names, *data.output_names]
    table = np.column_stack([t, data.u, data.y])
    if path.suffix == ".npz":
        np.savez(path, **{n: table[:, j] for j, n in enumerate(names)})
    else:
        with path.open("w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(names)
            w.writerows([repr(float(v)) for v in row] for row in table)
