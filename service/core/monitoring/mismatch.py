"""Per-channel model–plant mismatch from closed-loop innovations: a regression on each input–output pair's
innovation signature.

If the plant's response of output i to input j is (1 + δᵢⱼ) times the model's, the plant's output carries
δᵢⱼ yᵢⱼ(k) more than the model predicts, yᵢⱼ the model's own response of output i to input j. The
watched predictor (x̂ ← Φa x̂ + Γa u + Ka e, e = y − Ca x̂) turns that extra output into an innovation
δᵢⱼ ψᵢⱼ(k), ψᵢⱼ its response to an output disturbance eᵢ yᵢⱼ:

    ψ = d − Ca z,   z ← Φa z + Ka ψ,   d = eᵢ yᵢⱼ,   yᵢⱼ = Cᵢ x,  x ← Φ x + Γⱼ uⱼ

so the innovations are e(k) = Σ δᵢⱼ ψᵢⱼ(k) + white noise, and δ is a linear regression on ψ (the GLR of the
seed's FDI, with a gain in place of a bias). ψ(k) depends on the inputs up to k − 1 only, and a white
innovation is uncorrelated with the past, so the regression is unbiased in closed loop too, as long as
the innovations are white: an unmeasured disturbance the model's noise does not describe breaks that
(a controller rejecting it moves its inputs against it, and the data cannot tell that from a gain error),
which is why the watch (service.scan.kpi.watch) leaves disturbance transients out.

ψ is linear time-invariant in u: its impulse responses are computed once (`pair_impulse_responses`), and a
block's signatures come from one FFT convolution (`signatures`). In closed loop the fit is by instrumental
variables (service.scan.kpi.watch says which), block by block (`block_sums`), pooled over a window of
blocks with a batch-means covariance (`pooled_fit`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from apc_common.model import InnovationsModel

MAX_TAPS = 4096
TAP_TOLERANCE = 1e-6  # the impulse responses are cut where they have decayed below this fraction of their peak


def pair_list(model: InnovationsModel) -> list[tuple[int, int]]:
    """Every (output, input) pair, output-major: the regression's columns."""
    return [(i, j) for i in range(model.r) for j in range(model.m)]


def pair_impulse_responses(model: InnovationsModel, phi_a: np.ndarray, k_a: np.ndarray, c_a: np.ndarray,
                           max_taps: int = MAX_TAPS) -> np.ndarray:
    """ψ of each pair to a unit impulse on its input at k = 0, shape (taps, r, P); taps[0] is 0 (strictly
    causal). (phi_a, k_a, c_a): the watched predictor's augmented model."""
    pairs = pair_list(model)
    n, m, r, p = model.n, model.m, model.r, len(pairs)
    rows = np.array([i for i, _ in pairs])
    cols = np.array([j for _, j in pairs])
    x = np.zeros((n, m))
    z = np.zeros((phi_a.shape[0], p))
    d = np.zeros((r, p))
    out = []
    peak = 0.0
    quiet = 0
    for k in range(max_taps):
        d[rows, np.arange(p)] = (model.c @ x)[rows, cols]
        psi = d - c_a @ z
        out.append(psi.copy())
        size = float(np.max(np.abs(psi)))
        peak = max(peak, size)
        quiet = quiet + 1 if k > 0 and size <= TAP_TOLERANCE * peak else 0
        if quiet > 20:  # decayed (and stays so over a few samples: not a zero crossing)
            break
        z = phi_a @ z + k_a @ psi
        x = model.phi @ x + (model.gamma if k == 0 else 0.0)
    return np.array(out)


class Signatures:
    """Ψ[k, :, p] = Σ_τ h[τ, :, p] u[k − τ, inputs[p]] for k = 0 … N−1 of `u` (N, m) (inputs before k = 0
    taken as zero: pass enough history before the rows you use), by one FFT convolution; the impulse
    responses' transform is kept per length (it is the same every block)."""

    def __init__(self, h: np.ndarray, inputs: np.ndarray) -> None:
        self.h, self.inputs = h, inputs
        self._spectra: dict[int, np.ndarray] = {}

    def __call__(self, u: np.ndarray) -> np.ndarray:
        n, taps = u.shape[0], self.h.shape[0]
        size = 1 << int(np.ceil(np.log2(max(n + taps, 2))))
        hf = self._spectra.get(size)
        if hf is None:
            hf = self._spectra[size] = np.fft.rfft(self.h, size, axis=0)  # (F, r, P)
        uf = np.fft.rfft(u, size, axis=0)  # (F, m)
        return np.fft.irfft(hf * uf[:, None, self.inputs], size, axis=0)[:n]


def signatures(h: np.ndarray, u: np.ndarray, inputs: np.ndarray) -> np.ndarray:
    """`Signatures(h, inputs)(u)`, once."""
    return Signatures(h, inputs)(u)


@dataclass(frozen=True)
class MismatchFit:
    """δ̂ per hypothesis (the plant's gain relative to the model's, minus 1), its standard deviation (inf:
    the data does not identify it), the samples and the blocks it came from."""

    delta: np.ndarray
    sd: np.ndarray
    samples: int
    blocks: int

    def degraded(self, tolerance: float, z: float, weight: np.ndarray | float = 1.0) -> np.ndarray:
        """Hypotheses whose gain is off by more than `tolerance` with confidence z: w (|δ̂| − z·sd) > tolerance,
        w the hypothesis's weight (1, or a pair's share of its output's response: `pair_weights`)."""
        return weight * (np.abs(self.delta) - z * self.sd) > tolerance


@dataclass(frozen=True)
class BlockSums:
    """What one block of samples adds to an instrumental-variable fit: A = Σ Zᵀ W Ψ, d = Σ Zᵀ W e, and the
    diagonals of Σ Zᵀ W Z and Σ Ψᵀ W Ψ (which hypotheses the block informs at all)."""

    a: np.ndarray
    d: np.ndarray
    zz: np.ndarray
    pp: np.ndarray
    samples: int


def block_sums(e: np.ndarray, psi: np.ndarray, instruments: np.ndarray, weight: np.ndarray) -> BlockSums:
    """One block's sums for e (N, r) = Σ δ_h ψ_h + noise, instruments Z shaped as psi (N, r, H), weight Ve⁻¹."""
    zw = np.einsum("kip,ij->kjp", instruments, weight)  # Zᵀ W per sample, then contractions over (k, j)
    pw = np.einsum("kip,ij->kjp", psi, weight)
    return BlockSums(np.tensordot(zw, psi, axes=([0, 1], [0, 1])), np.tensordot(zw, e, axes=([0, 1], [0, 1])),
                     np.einsum("kjp,kjp->p", zw, instruments), np.einsum("kjp,kjp->p", pw, psi), e.shape[0])


def pooled_fit(blocks: list[BlockSums]) -> MismatchFit:
    """The instrumental-variable estimate over the blocks, δ̂ = (Σ A_b)⁻¹ Σ d_b, consistent whenever the
    instruments are uncorrelated with what the model does not explain; its covariance from the blocks'
    scores s_b = d_b − A_b δ̂ (batch means, A⁻¹ S A⁻ᵀ with S = Σ s_b s_bᵀ and one Bartlett lag between
    neighbouring blocks, which share the signatures' memory), so
    innovations that are not white with covariance Ve (an identified model's) do not inflate the tests. A
    hypothesis the instruments do not identify (no move reached it, or it cannot be told from another)
    gets δ̂ = 0 and sd = inf."""
    a_b, d_b = np.array([b.a for b in blocks]), np.array([b.d for b in blocks])
    a, d = a_b.sum(axis=0), d_b.sum(axis=0)
    zz, pp = sum(b.zz for b in blocks), sum(b.pp for b in blocks)
    sz, sp = np.sqrt(np.maximum(zz, 1e-300)), np.sqrt(np.maximum(pp, 1e-300))
    # Unit scales on both sides: the pseudo-inverse's cut-off is relative to each column's own size.
    inv = np.linalg.pinv(a / np.outer(sz, sp), rcond=1e-9) / np.outer(sp, sz)
    delta = inv @ d
    scores = d_b - a_b @ delta
    n = len(blocks)
    s = scores.T @ scores
    if n > 2:  # neighbouring blocks share a signature's memory: one Bartlett lag between them
        cross = scores[1:].T @ scores[:-1]
        s += 0.5 * (cross + cross.T)
    s *= n / (n - 1) if n > 1 else np.inf
    var = np.einsum("pq,qr,pr->p", inv, s, inv)
    top = max(float(np.max(zz)), float(np.max(pp)), 1e-300)
    resolved = np.linalg.norm(inv @ a - np.eye(a.shape[0]), axis=1) < 1e-6  # identified: in A's row space
    informed = (zz > 1e-12 * top) & (pp > 1e-12 * top) & resolved & np.isfinite(var)
    sd = np.where(informed, np.sqrt(np.maximum(np.where(np.isfinite(var), var, 0.0), 0.0)), np.inf)
    return MismatchFit(np.where(informed, delta, 0.0), sd, sum(b.samples for b in blocks), n)


# The hypotheses the watch tests, each a family of gain errors fitted jointly: every pair on its own, every
# input's gains together (a valve whose characteristic moved scales all of its pairs) and every output's
# (a transmitter re-ranged scales all of its pairs). Pooling a column's pairs gains power: three pairs
# that each moved 55–70 % are seen together when none is alone (SCP case 2, docs/kpi.md).
FAMILIES = ("pair", "input", "output")


def family_signatures(psi: np.ndarray, pairs: list[tuple[int, int]], r: int, m: int) -> dict[str, np.ndarray]:
    """The signatures of each family from the pairs' (N, r, P): an input's (output's) is the sum of its pairs'."""
    by_input = np.zeros((len(pairs), m))
    by_output = np.zeros((len(pairs), r))
    for p, (i, j) in enumerate(pairs):
        by_input[p, j] = by_output[p, i] = 1.0
    return {"pair": psi, "input": psi @ by_input, "output": psi @ by_output}


def family_sums(e: np.ndarray, psi: np.ndarray, instruments: np.ndarray, weight: np.ndarray,
                pairs: list[tuple[int, int]], r: int, m: int) -> dict[str, BlockSums]:
    """One block's sums of every family."""
    sigs, zs = family_signatures(psi, pairs, r, m), family_signatures(instruments, pairs, r, m)
    return {name: block_sums(e, sigs[name], zs[name], weight) for name in FAMILIES}


@dataclass(frozen=True)
class Verdict:
    """Each family's fit and flags, and the pairs they name: pair → (family, index in it) of the test that
    named it (its own test first, then its input's, then its output's)."""

    fits: dict[str, MismatchFit]
    flags: dict[str, np.ndarray]
    named: dict[int, tuple[str, int]]


def pair_weights(model: InnovationsModel, pairs: list[tuple[int, int]]) -> np.ndarray:
    """Each pair's steady-state gain relative to the largest of its output's: a 60 % error on a coupling a
    seventh the size of the output's main one (the CSTH's temperature ← level setpoint) moves the output
    less than a 10 % error on the main one, and is judged so."""
    g = np.abs(model.c @ np.linalg.solve(np.eye(model.n) - model.phi, model.gamma))
    top = np.maximum(g.max(axis=1), 1e-300)
    return np.array([g[i, j] / top[i] for i, j in pairs])


def judge(blocks: list[dict[str, BlockSums]], pairs: list[tuple[int, int]], tolerance: float, z: float,
          weights: np.ndarray) -> Verdict:
    """Pool every family over the blocks and name the pairs of each degraded hypothesis (`weights`: the
    pairs', `pair_weights`)."""
    fits = {name: pooled_fit([b[name] for b in blocks]) for name in FAMILIES}
    flags = {name: fit.degraded(tolerance, z, weights if name == "pair" else 1.0) for name, fit in fits.items()}
    named: dict[int, tuple[str, int]] = {}
    for p, (i, j) in enumerate(pairs):
        for family, index in (("pair", p), ("input", j), ("output", i)):
            if flags[family][index]:
                named[p] = (family, index)
                break
    return Verdict(fits, flags, named)


def hypotheses(r: int, m: int) -> int:
    """How many hypotheses one evaluation tests (the Bonferroni count)."""
    return r * m + r + m
