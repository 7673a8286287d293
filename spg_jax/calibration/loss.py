"""Losses between simulated and measured force curves.

Every (target, curve) pair is a *term*. Both curves are brought onto the term's common abscissa
(``points`` uniform samples over the target's window), the simulated one by linear resampling,
and both go through the same filter, so filter edge effects cancel. Each term is then made
dimensionless by the target's scale s (``normalize``): its RMS (default; a uniform x % error
of the curve costs (x/100)^2 whatever the unit, so thrust in N and torque in N m weigh alike)
or its range max - min (for curves riding on a large offset). The total loss is the weighted
mean of the terms, Σ w_k L_k / Σ w_k.

Metrics:

* ``mse``: mean over the grid of ((y_sim - y_target) / s)^2.
* ``shape``: the soft-DTW divergence (Cuturi & Blondel 2017; Blondel, Mensch & Vert 2021) of the
  two curves as point sequences in the normalized plane (x̃, ỹ) = ((x - lo) / (hi - lo), y / s),
  with squared Euclidean point cost, divided by the number of points:
  D(a, b) = sdtw(a, b) - (sdtw(a, a) + sdtw(b, b)) / 2.
  Like LS-OPT's curve mapping it compares *shapes*: each point may be matched to a nearby point
  of the other curve, so a curve shifted by δ along the abscissa costs about δ² per point (in
  units of the window) instead of (y' δ)² — tolerant to small shifts of steep rises, e.g. the
  contact onset of a drilling thrust curve. It is smooth (soft-min with temperature γ), zero for
  identical curves and non-negative (the Gaussian kernel of the squared Euclidean cost is
  positive definite), so it keeps the true parameters as its minimum. γ = ``shape_gamma``
  squared sample spacings of the normalized grid (default 1: alignments blur over about one
  sample). Cost: O(points²) per term, as a ``lax.scan`` over the anti-diagonals.
  Chosen over a discrete Fréchet distance (a min-max, not smooth) and over partial curve mapping
  (arc-length parameterization: not differentiable where the curve stalls).
"""
from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from .. import filters
from .job import FilterSpec, Job, JobError

__all__ = ["CurveTerm", "TermData", "build_terms", "apply_filter", "process", "mse", "soft_dtw", "shape_divergence",
           "make_loss", "residuals", "processed"]

_BIG = 1e10  # "infinite" soft-DTW boundary value (normalized cost units; finite so gradients stay finite)


@dataclasses.dataclass(frozen=True)
class CurveTerm:
    """Static description of one term (hashable, so compiled functions are reused across fits
    that differ only in target values): ``curve`` of the forward output on the uniform grid of
    ``points`` samples over [lo, hi] (SI abscissa), its SI ``unit``, normalized ``weight`` and
    filter. The target values live in the term's ``TermData``."""

    name: str
    curve: str
    unit: str
    lo: float
    hi: float
    points: int
    weight: float
    filter: FilterSpec

    @property
    def grid(self) -> np.ndarray:
        """[G] common abscissa (SI)."""
        return np.linspace(self.lo, self.hi, self.points)

    @property
    def spacing(self) -> float:
        return (self.hi - self.lo) / (self.points - 1)

    def normalized_points(self, y, scale):
        """[G] curve values -> [G, 2] points (x̃, ỹ) = ((x - lo) / (hi - lo), y / scale)."""
        xn = jnp.linspace(0.0, 1.0, self.points, dtype=y.dtype)
        return jnp.stack([xn, y / scale], axis=1)


@dataclasses.dataclass(frozen=True)
class TermData:
    """Target data of a term (a pytree, traced): processed target [G] (SI), its normalization
    scale (SI) and, for the shape metric, the target's self soft-DTW (normalized units)."""

    target: jax.Array
    scale: jax.Array
    target_self: jax.Array


jax.tree_util.register_dataclass(TermData, data_fields=["target", "scale", "target_self"], meta_fields=[])


def apply_filter(spec: FilterSpec, y, spacing: float):
    """Filter y [G] sampled at ``spacing`` (SI abscissa unit) as ``spec`` says."""
    if spec.kind == "none":
        return y
    if spec.kind == "moving_average":
        return filters.moving_average(y, spec.window, spacing)
    if spec.kind == "butterworth":
        return filters.butterworth_lowpass(y, spec.cutoff, spacing)
    raise ValueError(f"filter kind {spec.kind!r} is not one of ['none', 'moving_average', 'butterworth']")


def process(term: CurveTerm, x, y):
    """Curve (x [T], y [T]) -> [G] on the term's grid: linear resampling, then its filter."""
    return apply_filter(term.filter, filters.resample(x, y, jnp.asarray(term.grid)), term.spacing)


def mse(y, target, scale):
    """Mean of ((y - target) / scale)^2 over [G] samples."""
    return jnp.mean(((y - target) / scale) ** 2)


def _softmin(a, b, c, gamma):
    return -gamma * jax.nn.logsumexp(jnp.stack([a, b, c]) / -gamma, axis=0)


def soft_dtw(p, q, gamma):
    """Soft-DTW value of point sequences p [N, D] and q [M, D] with squared Euclidean cost.

    R[i, j] = C[i, j] + softmin_γ(R[i-1, j-1], R[i-1, j], R[i, j-1]), R[0, 0] = 0; returns
    R[N, M]. Evaluated along anti-diagonals by ``lax.scan`` (N + M - 1 steps of length N + 1).
    """
    cost = jnp.sum((p[:, None, :] - q[None, :, :]) ** 2, axis=-1)
    n, m = cost.shape
    i = jnp.arange(n + 1)
    big = jnp.asarray(_BIG, cost.dtype)
    d0 = jnp.where(i == 0, 0.0, big).astype(cost.dtype)  # diagonal i + j = 0
    d1 = jnp.full(n + 1, big, cost.dtype)                # diagonal 1: R[0, 1], R[1, 0]

    def step(carry, d):
        prev2, prev1 = carry
        j = d - i
        valid = (i >= 1) & (j >= 1) & (j <= m)
        c = cost[jnp.clip(i - 1, 0, n - 1), jnp.clip(j - 1, 0, m - 1)]
        shift = lambda v: jnp.concatenate([big[None], v[:-1]])  # v[i - 1]
        new = jnp.where(valid, c + _softmin(shift(prev2), shift(prev1), prev1, gamma), big)
        return (prev1, new), None

    (_, last), _ = jax.lax.scan(step, (d0, d1), jnp.arange(2, n + m + 1))
    return last[n]


def shape_divergence(term: CurveTerm, data: TermData, y, gamma):
    """Soft-DTW divergence of y [G] from the term's target, per grid point (normalized units)."""
    p = term.normalized_points(y, data.scale)
    q = term.normalized_points(data.target.astype(y.dtype), data.scale)
    return (soft_dtw(p, q, gamma) - 0.5 * soft_dtw(p, p, gamma) - 0.5 * data.target_self) / term.points


def _gamma(shape_gamma: float, points: int) -> float:
    """Soft-min temperature: shape_gamma squared sample spacings of the normalized grid."""
    return shape_gamma / (points - 1) ** 2


def build_terms(job: Job) -> tuple:
    """(terms, data): the job's static terms (weights normalized to sum 1) and
    {term name: TermData} with the targets processed on the host."""
    total = sum(w for t in job.targets for w in t.weights.values())
    terms, data = [], {}
    for t in job.targets:
        for curve, y in t.curves.items():
            term = CurveTerm(f"{t.name}:{curve}", t.forward_curve(curve), t.units[curve], t.window[0], t.window[1],
                             t.points, t.weights[curve] / total, t.filter)
            target = np.asarray(process(term, jnp.asarray(t.x), jnp.asarray(y)), float)
            scale = float(np.sqrt(np.mean(target ** 2)) if job.loss.normalize == "rms" else np.ptp(target))
            if not scale > 0:
                raise JobError(f"target {t.name!r}, curve {curve!r}: its {job.loss.normalize} over the window "
                               f"{list(t.window)} is zero, so it cannot normalize the loss")
            self_dtw = 0.0
            if job.loss.metric == "shape":
                pts = term.normalized_points(jnp.asarray(target), scale)
                self_dtw = float(soft_dtw(pts, pts, _gamma(job.loss.shape_gamma, t.points)))
            terms.append(term)
            data[term.name] = TermData(jnp.asarray(target), jnp.asarray(scale), jnp.asarray(self_dtw))
    return tuple(terms), data


def processed(terms, curves: dict) -> dict:
    """Forward output {curve: (x [T], y [T])} -> {term name: [G]} on each term's grid."""
    return {t.name: process(t, *curves[t.curve]) for t in terms}


def make_loss(terms, metric: str, shape_gamma: float = 1.0):
    """(curves, data) -> (total loss, {term name: term loss}) for ``metric`` (mse | shape)."""
    if metric not in ("mse", "shape"):
        raise ValueError(f"loss metric {metric!r} is not one of ['mse', 'shape']")

    def term_loss(t, d, y):
        if metric == "mse":
            return mse(y, d.target.astype(y.dtype), d.scale)
        return shape_divergence(t, d, y, _gamma(shape_gamma, t.points))

    def loss(curves, data):
        ys = processed(terms, curves)
        parts = {t.name: term_loss(t, data[t.name], ys[t.name]) for t in terms}
        return sum(t.weight * parts[t.name] for t in terms), parts

    return loss


def residuals(terms, curves: dict, data: dict):
    """Concatenated normalized residuals [Σ G]: sqrt(w / G) (y_sim - y_target) / s, so that
    their sum of squares is the mse loss."""
    ys = processed(terms, curves)
    return jnp.concatenate([
        jnp.sqrt(t.weight / t.points) * (ys[t.name] - data[t.name].target.astype(ys[t.name].dtype)) / data[t.name].scale
        for t in terms
    ])
