"""Gaussian mixtures over reward weights and their EM fit (the second stage of SIRL's MCEM).

The reward weights follow ``h(W | Theta2) = sum_k alpha_k N(W | mu_k, Sigma_k)`` (design.md section 7).
Each MCEM iteration fits this K-component mixture to the sampled first-stage weights ``{W_i^m}`` by EM,
warm-started from the previous iteration's ``Theta2^t``:

- E step: ``r_ik = alpha_k N(x_i | mu_k, Sigma_k) / sum_j alpha_j N(x_i | mu_j, Sigma_j)``;
- M step: ``n_k = sum_i r_ik``, ``alpha_k = n_k / N``, ``mu_k = sum_i r_ik x_i / n_k``,
  ``Sigma_k = sum_i r_ik (x_i - mu_k)(x_i - mu_k)^T / n_k + reg_covar * I``.

The arithmetic, the stopping rule and the loop order are those of scikit-learn's ``GaussianMixture``
(``n_k`` carries the same ``10 * eps`` guard), so that from the same start the two give the same fit.

Conventions:

- Covariances are always stored as full ``[K, D, D]`` matrices, also for ``covariance_type="diag"``,
  whose fits have exactly zero off-diagonal entries. With ``"diag"``, :func:`fit_em` reads only the
  diagonals (of the start too), so its E and M steps cost ``O(N K D)`` rather than ``O(N K D^2 + K D^3)``.
- Components keep their order: EM never permutes them, so a warm start keeps labels stable across MCEM
  iterations (label switching is left to the warm start; nothing relabels).
- An *empty* component (effective sample count below :data:`EMPTY_COMPONENT_THRESHOLD`) keeps its previous
  mean and covariance; its weight takes the M-step value (about 0, kept positive by the ``10 * eps``
  guard) so that the weights stay a probability vector. Empty components are counted in
  :attr:`EMInfo.n_empty`.
- Full covariances get, besides ``reg_covar``, a round-off floor ``D eps max_j (S_k)_jj`` (see :func:`m_step`):
  with about as few points in a component as there are dimensions (SIRL's first iteration: ``N_0 = 10``
  draws, 3 components in 4 dimensions) the float32 scatter is rank-deficient and its round-off can exceed
  ``reg_covar``, which made EM return NaN weights, means and covariances. A *degenerate* component whose
  M-step covariance still fails to factor (or whose parameters are not finite) keeps its previous mean and
  covariance, like an empty one, and is counted in :attr:`EMInfo.n_degenerate`. So finite data and a finite,
  positive-definite start never give non-finite parameters.
- Nothing under ``jit`` raises: trouble (empty or degenerate components, non-finite values) is reported in
  :class:`EMInfo`.
"""

from __future__ import annotations

import functools
import math
from typing import Any, Literal, NamedTuple

import jax
import jax.numpy as jnp
import numpyro.distributions as dist
from jax.scipy.linalg import solve_triangular
from jax.scipy.special import logsumexp

#: A component whose effective sample count ``n_k / mean(sample_weight)`` (``n_k = sum_i w_i r_ik``)
#: falls below this is *empty*: its M-step mean and covariance would be set by the tail of the nearest
#: point (or by the ``10 * eps`` guard alone), so the previous ones are kept.
EMPTY_COMPONENT_THRESHOLD = 1e-3

CovarianceType = Literal["full", "diag"]
_COVARIANCE_TYPES = ("full", "diag")


class GaussianMixture(NamedTuple):
    """Parameters ``Theta2 = (alpha, mu, Sigma)`` of a K-component Gaussian mixture (a pytree).

    Attributes
    ----------
    weights : float[K]
        Mixing proportions ``alpha_k``; non-negative, sum to 1.
    means : float[K, D]
        Component means ``mu_k``.
    covariances : float[K, D, D]
        Component covariances ``Sigma_k``, always stored full; a diagonal mixture has zero off-diagonals.
    """

    weights: Any
    means: Any
    covariances: Any

    @property
    def n_components(self) -> int:
        return int(self.means.shape[0])

    @property
    def n_features(self) -> int:
        return int(self.means.shape[1])


class EMInfo(NamedTuple):
    """Diagnostics of one :func:`fit_em` run (arrays, so it can leave ``jit``).

    Attributes
    ----------
    n_iter : int32
        Number of EM iterations (E step + M step) performed, as scikit-learn's ``n_iter_``.
    converged : bool
        Whether the change of the mean log-likelihood fell below ``tol`` within ``max_iter`` iterations.
    log_likelihood : float
        Mean (sample-weighted) log-likelihood per sample computed by the last E step, i.e. under the
        parameters *before* the last M step -- scikit-learn's ``lower_bound_``. ``-inf`` if
        ``max_iter == 0``.
    n_empty : int32
        Number of components that were empty (see :data:`EMPTY_COMPONENT_THRESHOLD`) at the last M step.
    n_nonfinite : int32
        Number of non-finite entries in the returned parameters (0 for a healthy fit; always 0 for finite
        data and a finite positive-definite start).
    n_degenerate : int32
        Number of components whose M-step update was refused at some iteration (covariance not positive
        definite in the working precision, or non-finite parameters): they kept their previous mean and
        covariance there.
    """

    n_iter: Any
    converged: Any
    log_likelihood: Any
    n_empty: Any
    n_nonfinite: Any
    n_degenerate: Any = 0


def init_mixture(
    key: jax.Array,
    *,
    n_components: int,
    n_features: int,
    init_scale: float = 1.0,
    dtype: Any = jnp.float32,
) -> GaussianMixture:
    """Random start ``Theta2^0`` (design.md section 7).

    ``alpha_k = 1 / K``, ``mu_k ~ N(0, init_scale^2 I)``, ``Sigma_k = init_scale^2 I``.
    """
    weights = jnp.full((n_components,), 1.0 / n_components, dtype=dtype)
    means = init_scale * jax.random.normal(key, (n_components, n_features), dtype=dtype)
    covariances = jnp.broadcast_to(
        (init_scale**2) * jnp.eye(n_features, dtype=dtype), (n_components, n_features, n_features)
    )
    return GaussianMixture(weights, means, covariances)


def _component_log_prob(mixture: GaussianMixture, x: jax.Array, *, diag: bool = False) -> jax.Array:
    """``log N(x_i | mu_k, Sigma_k)`` as ``[N, K]``; with ``diag`` only the diagonals of Sigma are read."""
    n_features = x.shape[-1]
    diff = x[:, None, :] - mixture.means[None, :, :]  # [N, K, D]
    if diag:
        var = jnp.diagonal(mixture.covariances, axis1=-2, axis2=-1)  # [K, D]
        maha = jnp.sum(diff**2 / var, axis=-1)
        log_det = jnp.sum(jnp.log(var), axis=-1)
    else:
        chol = jnp.linalg.cholesky(mixture.covariances)  # [K, D, D]
        z = solve_triangular(chol, jnp.transpose(diff, (1, 2, 0)), lower=True)  # [K, D, N]
        maha = jnp.sum(z**2, axis=1).T
        log_det = 2.0 * jnp.sum(jnp.log(jnp.diagonal(chol, axis1=-2, axis2=-1)), axis=-1)
    return -0.5 * (n_features * math.log(2.0 * math.pi) + maha + log_det)


def _weighted_mean(values: jax.Array, sample_weight: jax.Array | None) -> jax.Array:
    if sample_weight is None:
        return jnp.mean(values)
    return jnp.sum(sample_weight * values) / jnp.sum(sample_weight)


def log_prob(mixture: GaussianMixture, x: jax.Array) -> jax.Array:
    """Per-point log density ``log h(x_i | Theta2)`` of ``x[N, D]``, as ``[N]``.

    ``logsumexp_k (log alpha_k + log N(x_i | mu_k, Sigma_k))`` with Gaussians evaluated through the
    Cholesky factor of ``Sigma_k``.
    """
    return logsumexp(jnp.log(mixture.weights) + _component_log_prob(mixture, x), axis=-1)


def _e_step(
    mixture: GaussianMixture, x: jax.Array, sample_weight: jax.Array | None, *, diag: bool
) -> tuple[jax.Array, jax.Array]:
    weighted = jnp.log(mixture.weights) + _component_log_prob(mixture, x, diag=diag)
    log_norm = logsumexp(weighted, axis=-1)
    resp = jnp.exp(weighted - log_norm[:, None])
    return resp, _weighted_mean(log_norm, sample_weight)


def e_step(
    mixture: GaussianMixture, x: jax.Array, sample_weight: jax.Array | None = None
) -> tuple[jax.Array, jax.Array]:
    """E step: responsibilities ``r_ik = p(z_i = k | x_i, Theta2)`` and the mean log-likelihood.

    Parameters
    ----------
    mixture : GaussianMixture
        Current parameters ``Theta2^t``.
    x : float[N, D]
        Data (the first-stage weights ``W_i^m``).
    sample_weight : float[N], optional
        Non-negative weights of the points; the mean log-likelihood is then a weighted mean.

    Returns
    -------
    resp : float[N, K]
        ``r_ik = alpha_k N(x_i | mu_k, Sigma_k) / sum_j alpha_j N(x_i | mu_j, Sigma_j)``; rows sum to 1.
    mean_log_likelihood : float
        ``sum_i w_i log h(x_i | Theta2) / sum_i w_i`` (plain mean without weights).
    """
    return _e_step(mixture, x, sample_weight, diag=False)


def _check_covariance_type(covariance_type: str) -> None:
    if covariance_type not in _COVARIANCE_TYPES:
        raise ValueError(f"covariance_type must be one of {_COVARIANCE_TYPES}, got {covariance_type!r}")


def _m_step(
    x: jax.Array,
    resp: jax.Array,
    *,
    covariance_type: str,
    reg_covar: Any,
    sample_weight: jax.Array | None,
    previous: GaussianMixture | None,
) -> tuple[GaussianMixture, jax.Array]:
    """The M step and the mask of empty components ``[K]``."""
    _check_covariance_type(covariance_type)
    n_features = x.shape[-1]
    wresp = resp if sample_weight is None else resp * sample_weight[:, None]
    nk_raw = jnp.sum(wresp, axis=0)
    nk = nk_raw + 10 * jnp.finfo(resp.dtype).eps  # scikit-learn's guard against n_k == 0
    weights = nk / jnp.sum(nk)
    means = (wresp.T @ x) / nk[:, None]
    diff = x[:, None, :] - means[None, :, :]  # [N, K, D]
    eye = jnp.eye(n_features, dtype=x.dtype)
    if covariance_type == "full":
        scatter = jnp.einsum("nk,nkd,nke->kde", wresp, diff, diff) / nk[:, None, None]
        # reg_covar plus a round-off floor D * eps * max_j S_jj: a rank-deficient scatter computed in float32
        # has round-off of that size, which reg_covar alone may not cover (negligible in float64)
        floor = n_features * jnp.finfo(x.dtype).eps * jnp.max(jnp.diagonal(scatter, axis1=-2, axis2=-1), axis=-1)
        covariances = scatter + (reg_covar + floor)[:, None, None] * eye
    else:
        var = jnp.einsum("nk,nkd->kd", wresp, diff**2) / nk[:, None] + reg_covar
        covariances = var[:, :, None] * eye
    mean_weight = 1.0 if sample_weight is None else jnp.mean(sample_weight)
    empty = nk_raw / mean_weight < EMPTY_COMPONENT_THRESHOLD
    if previous is not None:
        means = jnp.where(empty[:, None], previous.means.astype(means.dtype), means)
        old_cov = previous.covariances.astype(covariances.dtype)
        if covariance_type == "diag":
            old_cov = jnp.diagonal(old_cov, axis1=-2, axis2=-1)[:, :, None] * eye
        covariances = jnp.where(empty[:, None, None], old_cov, covariances)
    return GaussianMixture(weights, means, covariances), empty


def m_step(
    x: jax.Array,
    resp: jax.Array,
    *,
    covariance_type: CovarianceType = "full",
    reg_covar: float = 1e-6,
    sample_weight: jax.Array | None = None,
    previous: GaussianMixture | None = None,
) -> GaussianMixture:
    """M step: maximise the expected complete-data log-likelihood given responsibilities.

    With ``n_k = sum_i w_i r_ik + 10 eps`` (scikit-learn's guard), ``alpha_k = n_k / sum_j n_j``,
    ``mu_k = sum_i w_i r_ik x_i / n_k`` and ``Sigma_k = S_k + reg_covar * I`` with the scatter ``S_k = sum_i
    w_i r_ik (x_i - mu_k)(x_i - mu_k)^T / n_k`` (only its diagonal for ``"diag"``). ``w_i = 1`` without
    ``sample_weight``. Full covariances also get a round-off floor ``D eps max_j (S_k)_jj`` on the diagonal
    (``eps`` of the data's dtype: about ``5e-7`` times the largest variance in float32 with D = 4, negligible in
    float64), so that a rank-deficient scatter stays positive definite in the working precision.

    Parameters
    ----------
    x : float[N, D]
        Data.
    resp : float[N, K]
        Responsibilities from :func:`e_step`.
    covariance_type : {"full", "diag"}
        Covariance structure; ``"diag"`` covariances are returned as full matrices with zero off-diagonals.
    reg_covar : float
        Added to the diagonal of every covariance (keeps them positive definite).
    sample_weight : float[N], optional
        Non-negative weights of the points.
    previous : GaussianMixture, optional
        If given, empty components (see :data:`EMPTY_COMPONENT_THRESHOLD`) keep its means and covariances.

    Returns
    -------
    GaussianMixture
        The updated parameters, components in the order of ``resp``'s columns.
    """
    mixture, _ = _m_step(
        x,
        resp,
        covariance_type=covariance_type,
        reg_covar=reg_covar,
        sample_weight=sample_weight,
        previous=previous,
    )
    return mixture


def _count_nonfinite(mixture: GaussianMixture) -> jax.Array:
    return sum(jnp.sum(~jnp.isfinite(leaf)) for leaf in mixture).astype(jnp.int32)


def fit_em(
    x: jax.Array,
    init: GaussianMixture,
    *,
    covariance_type: CovarianceType = "full",
    max_iter: int = 1000,
    tol: float = 1e-6,
    reg_covar: float = 1e-6,
    sample_weight: jax.Array | None = None,
) -> tuple[GaussianMixture, EMInfo]:
    """Fit the mixture to ``x`` by EM, warm-started from ``init`` (the second stage of MCEM).

    The loop is scikit-learn's ``GaussianMixture.fit`` with a single initialisation: starting from
    ``lower_bound = -inf``, each iteration runs an E step on the current parameters (giving their mean
    log-likelihood ``ll``), then an M step, then sets ``lower_bound = ll`` and stops if
    ``|ll - previous lower_bound| < tol``. So at least two iterations are needed to converge, and the
    reported log-likelihood belongs to the parameters before the last M step. The loop also stops if the
    log-likelihood becomes non-finite (then ``converged`` is ``False``). Runs jitted (a
    ``lax.while_loop``); ``covariance_type`` and ``max_iter`` are static, so repeated calls with the same
    shapes reuse one compilation whichever keywords are given; it can also be called inside ``jit``.

    Parameters
    ----------
    x : float[N, D]
        Data; its dtype sets the dtype of the computation (``init`` is cast to it).
    init : GaussianMixture
        Start ``Theta2^t``; with ``"diag"`` only the diagonals of its covariances are read.
    covariance_type : {"full", "diag"}
        Covariance structure of the fit.
    max_iter : int
        Maximum number of EM iterations (``max_em``); 0 returns ``init``.
    tol : float
        Convergence threshold on the change of the mean log-likelihood.
    reg_covar : float
        Added to the diagonal of every covariance.
    sample_weight : float[N], optional
        Non-negative weights of the points (responsibilities and the mean log-likelihood are weighted).

    Returns
    -------
    mixture : GaussianMixture
        Fitted ``Theta2^{t+1}``, components in the order of ``init``.
    info : EMInfo
        Iterations, convergence, final log-likelihood, empty and non-finite counts.
    """
    _check_covariance_type(covariance_type)
    # Every argument is passed explicitly, so that omitted defaults do not become compile-time constants
    # of a separate trace: one compilation per (shapes, dtypes, covariance_type, max_iter, weighted or not).
    return _fit_em(x, init, covariance_type, max_iter, tol, reg_covar, sample_weight)


@functools.partial(jax.jit, static_argnums=(2, 3))
def _fit_em(
    x: jax.Array,
    init: GaussianMixture,
    covariance_type: str,
    max_iter: int,
    tol: Any,
    reg_covar: Any,
    sample_weight: jax.Array | None,
) -> tuple[GaussianMixture, EMInfo]:
    diag = covariance_type == "diag"
    init = GaussianMixture(*(jnp.asarray(leaf, dtype=x.dtype) for leaf in init))
    if diag:
        init = init._replace(
            covariances=jnp.diagonal(init.covariances, axis1=-2, axis2=-1)[:, :, None]
            * jnp.eye(x.shape[-1], dtype=x.dtype)
        )
    if sample_weight is not None:
        sample_weight = jnp.asarray(sample_weight, dtype=x.dtype)
    neg_inf = jnp.asarray(-jnp.inf, dtype=x.dtype)

    def cond(carry):
        n_iter, _, lower_bound, converged, _, _ = carry
        healthy = jnp.isfinite(lower_bound) | (n_iter == 0)
        return (n_iter < max_iter) & ~converged & healthy

    def body(carry):
        n_iter, previous, prev_lower_bound, _, _, degenerate_ever = carry
        resp, lower_bound = _e_step(previous, x, sample_weight, diag=diag)
        mixture, empty = _m_step(
            x,
            resp,
            covariance_type=covariance_type,
            reg_covar=reg_covar,
            sample_weight=sample_weight,
            previous=previous,
        )
        degenerate = _degenerate(mixture, diag=diag)
        mixture = GaussianMixture(
            jnp.where(jnp.all(jnp.isfinite(mixture.weights)), mixture.weights, previous.weights),
            jnp.where(degenerate[:, None], previous.means, mixture.means),
            jnp.where(degenerate[:, None, None], previous.covariances, mixture.covariances),
        )
        # a non-finite E step (e.g. a start that is not positive definite) keeps the previous parameters
        keep = jnp.isfinite(lower_bound)
        mixture = jax.tree.map(lambda new, old: jnp.where(keep, new, old), mixture, previous)
        converged = jnp.abs(lower_bound - prev_lower_bound) < tol
        return (
            n_iter + 1,
            mixture,
            lower_bound,
            converged,
            jnp.sum(empty).astype(jnp.int32),
            degenerate_ever | (degenerate & keep),
        )

    n_comp = init.means.shape[0]
    carry = (jnp.int32(0), init, neg_inf, jnp.bool_(False), jnp.int32(0), jnp.zeros((n_comp,), bool))
    n_iter, mixture, lower_bound, converged, n_empty, degenerate = jax.lax.while_loop(cond, body, carry)
    info = EMInfo(
        n_iter, converged, lower_bound, n_empty, _count_nonfinite(mixture), jnp.sum(degenerate).astype(jnp.int32)
    )
    return mixture, info


def _degenerate(mixture: GaussianMixture, *, diag: bool) -> jax.Array:
    """Components ``[K]`` whose parameters are not finite or whose covariance is not positive definite in the
    working precision (its Cholesky factorisation fails; for diagonal covariances, a variance <= 0)."""
    cov = mixture.covariances
    n_features = cov.shape[-1]
    finite = jnp.all(jnp.isfinite(mixture.means), axis=-1) & jnp.all(jnp.isfinite(cov), axis=(-2, -1))
    if diag:
        pd = jnp.all(jnp.diagonal(cov, axis1=-2, axis2=-1) > 0, axis=-1)
    else:
        safe = jnp.where(finite[:, None, None], cov, jnp.eye(n_features, dtype=cov.dtype))
        pivots = jnp.diagonal(jnp.linalg.cholesky(safe), axis1=-2, axis2=-1)
        pd = jnp.all(jnp.isfinite(pivots) & (pivots > 0), axis=-1)
    return ~(finite & pd)


def as_distribution(mixture: GaussianMixture) -> dist.MixtureSameFamily:
    """``h(. | Theta2)`` as a NumPyro distribution (``MultivariateNormal`` components via ``scale_tril``)."""
    return dist.MixtureSameFamily(
        dist.Categorical(probs=mixture.weights),
        dist.MultivariateNormal(mixture.means, scale_tril=jnp.linalg.cholesky(mixture.covariances)),
    )


def sample(key: jax.Array, mixture: GaussianMixture, n: int) -> jax.Array:
    """Draw ``x[n, D]`` i.i.d. from ``h(. | Theta2)`` (deterministic given ``key``)."""
    return as_distribution(mixture).sample(key, (n,))


def flatten_params(mixture: GaussianMixture, which: Literal["all", "alpha_mu"] = "all") -> jax.Array:
    """``Theta`` for the MCEM stopping rule: ``(alpha, mu[, Sigma])`` flattened, components in fixed order.

    ``which="all"`` gives ``K + K D + K D^2`` entries (the full ``Sigma`` matrices, so symmetric entries
    appear twice and a diagonal mixture's zero off-diagonals are included: neither changes a max-relative-
    change rule); ``which="alpha_mu"`` gives the ``K + K D`` entries of ``(alpha, mu)``.
    """
    parts = [jnp.ravel(mixture.weights), jnp.ravel(mixture.means)]
    if which == "all":
        parts.append(jnp.ravel(mixture.covariances))
    elif which != "alpha_mu":
        raise ValueError(f"which must be 'all' or 'alpha_mu', got {which!r}")
    return jnp.concatenate(parts)
