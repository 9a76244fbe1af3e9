"""The reward-weight mixture ``h(W | Theta2)`` as a plain NumPyro model (design.md section 7)."""

from __future__ import annotations

import numpyro

from psirl.mixture import GaussianMixture, as_distribution


def reward_mixture(weights, locs, covariances, n=None, W=None):
    """h(W | Theta2) = sum_k alpha_k N(W | mu_k, Sigma_k) over ``n`` i.i.d. reward-weight vectors.

    Parameters
    ----------
    weights : float[K]
        Mixing proportions ``alpha``.
    locs : float[K, D]
        Component means ``mu``.
    covariances : float[K, D, D]
        Component covariances ``Sigma`` (full matrices; the components use their Cholesky factors).
    n : int, optional
        Number of draws; defaults to ``len(W)`` when ``W`` is observed, else 1.
    W : float[n, D], optional
        Observed reward weights.

    Returns
    -------
    float[n, D]
        The sample site ``"W"``.
    """
    if n is None:
        n = 1 if W is None else W.shape[0]
    mix = as_distribution(GaussianMixture(weights, locs, covariances))
    with numpyro.plate("samples", n):
        return numpyro.sample("W", mix, obs=W)
