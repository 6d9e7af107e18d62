"""The detection EM and its k-means against textbook implementations written here.

The library's EM works component-major with reused buffers and counts a responsibility below
e^-700 (relative to a sample's best component) as zero; these tests check it against a plain
sample-major EM (scipy's Gaussian log-densities and logsumexp, scikit-learn's M-step formulas)
on scenes where that floor binds for most (sample, component) pairs.
"""

import numpy as np
import pytest
from scipy.special import logsumexp
from scipy.stats import multivariate_normal

import perception.detect as detect
from perception import fit_weighted_gmm
from perception.detect import find_centres, stratified_samples
from perception.scenes.render import render_gaussian_blobs

EPS = np.finfo(np.float64).eps


def reference_em(X, w, resp, means_init, reg_covar=1e-6, tol=1e-3, max_iter=100):
    """Weighted EM as scikit-learn's GaussianMixture runs it with ``means_init``: weights and
    covariances from the initial responsibilities, the means given."""

    def m_step(resp):
        r = resp * w[:, None]
        nk = r.sum(axis=0) + 10 * EPS
        means = (r.T @ X) / nk[:, None]
        covs = np.stack([(r[:, k, None] * (X - means[k])).T @ (X - means[k]) / nk[k]
                         + reg_covar * np.eye(2) for k in range(len(nk))])
        return nk, means, covs

    nk, _, covs = m_step(resp)
    weights, means = nk / w.sum(), means_init
    lower_bound, n_iter = -np.inf, 0
    for n_iter in range(1, max_iter + 1):  # noqa: B007
        log_prob = np.stack([np.log(weights[k]) + multivariate_normal(means[k], covs[k]).logpdf(X)
                             for k in range(len(weights))], axis=1)
        log_norm = logsumexp(log_prob, axis=1)
        resp = np.exp(log_prob - log_norm[:, None])
        prev, lower_bound = lower_bound, float(np.dot(w, log_norm) / w.sum())
        nk, means, covs = m_step(resp)
        weights = nk / nk.sum()
        if abs(lower_bound - prev) < tol:
            break
    return weights, means, covs, n_iter, lower_bound


def far_apart_scene():
    """Pedestrian-like blobs, metres apart on a 200 × 200 grid of 0.5 m, two of them touching."""
    means = np.array([[-40.0, -40.0], [-38.2, -36.9], [35.0, -30.0], [-20.0, 40.0], [30.0, 30.0],
                      [40.0, 0.0]])
    sds = np.array([[0.6, 0.55], [0.7, 0.6], [0.55, 0.8], [0.9, 0.6], [0.6, 0.6], [0.65, 0.7]])
    rho = np.array([0.0, 0.3, -0.2, 0.1, 0.0, 0.4])
    covs = np.array([[[a * a, r * a * b], [r * a * b, b * b]] for (a, b), r in zip(sds, rho)])
    probs = render_gaussian_blobs(means, covs, [4.5, 3.5, 4.0, 4.2, 3.0, 4.4])
    cells, counts = stratified_samples(probs, 100)
    peaks = find_centres(probs, 0.1)
    return cells, counts, peaks


def nearest_peak_resp(cells, peaks):
    labels = np.argmin(((cells[:, None] - peaks[None]) ** 2).sum(-1), axis=1)
    return np.eye(len(peaks))[labels]


def test_floor_binds_for_most_pairs_of_the_far_apart_scene():
    # The scene must exercise the e^-700 floor, or the comparisons below prove nothing about it.
    cells, counts, peaks = far_apart_scene()
    _, means, covs, _, _ = reference_em(cells, counts, nearest_peak_resp(cells, peaks), peaks)
    log_prob = np.stack([multivariate_normal(m, c).logpdf(cells) for m, c in zip(means, covs)],
                        axis=1)
    gap = log_prob - log_prob.max(axis=1, keepdims=True)
    assert np.mean(gap < detect._LOG_RESP_FLOOR) > 0.5


@pytest.mark.parametrize("max_iter, tol", [(1, 0.0), (4, 0.0), (100, 1e-3), (100, 1e-8)])
def test_em_equals_the_textbook_em_where_the_floor_binds(max_iter, tol):
    cells, counts, peaks = far_apart_scene()
    resp = nearest_peak_resp(cells, peaks)
    weights, means, covs, n_iter, lower_bound = reference_em(cells, counts, resp, peaks,
                                                             tol=tol, max_iter=max_iter)
    fit = fit_weighted_gmm(cells, counts, peaks, resp_init=resp, tol=tol, max_iter=max_iter)
    assert fit.n_iter == n_iter
    # Cell units; the zero off-diagonal of a round blob is known only to rounding, hence atol.
    np.testing.assert_allclose(fit.weights, weights, rtol=1e-9)
    np.testing.assert_allclose(fit.means, means, rtol=1e-9, atol=1e-10)
    np.testing.assert_allclose(fit.covariances, covs, rtol=1e-9, atol=1e-10)
    assert fit.lower_bound == pytest.approx(lower_bound, rel=1e-12)


def test_blocked_em_equals_the_textbook_em(monkeypatch):
    # Blocks of samples (bounded memory for noise grids) share the buffers of the first block;
    # the last, shorter block must use only its own part of them.
    cells, counts, peaks = far_apart_scene()
    resp = nearest_peak_resp(cells, peaks)
    monkeypatch.setattr(detect, "_BLOCK", 37 * len(peaks))
    chunks = detect._row_chunks(len(cells), len(peaks))
    assert len(chunks) > 3 and len(range(*chunks[-1].indices(len(cells)))) < 37
    weights, means, covs, n_iter, _ = reference_em(cells, counts, resp, peaks, tol=1e-8)
    fit = fit_weighted_gmm(cells, counts, peaks, resp_init=resp, tol=1e-8)
    assert fit.n_iter == n_iter
    np.testing.assert_allclose(fit.means, means, rtol=1e-9, atol=1e-10)
    np.testing.assert_allclose(fit.covariances, covs, rtol=1e-9, atol=1e-10)


def reference_kmeans(X, w, centres, max_iter=300):
    """Weighted Lloyd iterations on explicit squared distances."""
    centres = centres.copy()
    labels = None
    for _ in range(max_iter):
        new = np.argmin(((X[:, None, :] - centres[None]) ** 2).sum(-1), axis=1)
        if labels is not None and np.array_equal(new, labels):
            break
        labels = new
        for k in range(len(centres)):
            if w[labels == k].sum() > 0:
                centres[k] = (w[labels == k] @ X[labels == k]) / w[labels == k].sum()
    return labels


@pytest.mark.parametrize("seed", range(4))
def test_kmeans_labels_equal_lloyds_on_explicit_distances(seed, monkeypatch):
    # Continuous points (no ties), some centres far from every point (empty clusters keep
    # their centre); the blocked path must give the same labels.
    rng = np.random.default_rng(seed)
    X = np.concatenate([rng.normal(c, 1.5, (80, 2)) for c in rng.uniform(-30, 30, (5, 2))])
    w = rng.uniform(0.5, 3.0, len(X))
    centres = np.concatenate([X[rng.choice(len(X), 6, replace=False)], [[500.0, -500.0]]])
    expected = reference_kmeans(X, w, centres)
    np.testing.assert_array_equal(detect._weighted_kmeans_labels(X, w, centres), expected)
    monkeypatch.setattr(detect, "_BLOCK", 7 * 50)
    chunks = detect._row_chunks(len(X), len(centres))
    assert len(chunks) > 5
    np.testing.assert_array_equal(detect._weighted_kmeans_labels(X, w, centres, chunks=chunks),
                                  expected)
