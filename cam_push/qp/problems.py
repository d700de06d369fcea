"""Random QPs in OSQP form (float64 numpy): the problem sets of the QP benchmark
(``benchmarks/qp_bench.py``, ``benchmarks/qp_probe.py``) and of the tests.

``random_qp_batch(1000 + n, count, n, m)`` is the benchmark's set of size (n, m);
``to_qpsolvers`` converts a problem to the form of the qpsolvers references.
"""

from __future__ import annotations

import numpy as np


def random_feasible_qp(
    rng: np.random.Generator,
    n: int,
    m: int,
    *,
    n_eq: int | None = None,
    frac_one_sided: float = 0.3,
    cond: float = 1e3,
):
    """Random strictly convex, feasible QP in OSQP form (float64 numpy).

    P has eigenvalues log-uniform in [1/cond, 1] * 10 (condition number up to ``cond``); A is
    Gaussian; bounds are built around a random feasible point: ``n_eq`` equality rows (default
    random in [1, n // 3]), then two-sided rows, a fraction ``frac_one_sided`` of them one-sided.

    Returns ``P: (n, n), q: (n,), A: (m, n), l: (m,), u: (m,)``.
    """
    Q, _ = np.linalg.qr(rng.standard_normal((n, n)))
    lam = 10.0 * 10.0 ** rng.uniform(-np.log10(cond), 0.0, n)
    P = (Q * lam) @ Q.T
    P = 0.5 * (P + P.T)
    q = 10.0 * rng.standard_normal(n)
    A = rng.standard_normal((m, n))
    x0 = rng.standard_normal(n)
    Ax0 = A @ x0
    if n_eq is None:
        n_eq = int(rng.integers(1, max(2, n // 3) + 1))
    n_eq = min(n_eq, m, n - 1)
    slack_l = rng.uniform(0.05, 1.0, m)
    slack_u = rng.uniform(0.05, 1.0, m)
    l = Ax0 - slack_l
    u = Ax0 + slack_u
    l[:n_eq] = u[:n_eq] = Ax0[:n_eq]
    one = rng.uniform(size=m) < frac_one_sided
    one[:n_eq] = False
    side = rng.uniform(size=m) < 0.5
    l[one & side] = -np.inf
    u[one & ~side] = np.inf
    return P, q, A, l, u


def random_qp_batch(seed: int, count: int, n: int, m: int, **kw):
    """``count`` problems of :func:`random_feasible_qp` of shape (n, m) stacked on a leading
    axis (``rng = np.random.default_rng(seed)``)."""
    rng = np.random.default_rng(seed)
    probs = [random_feasible_qp(rng, n, m, **kw) for _ in range(count)]
    return tuple(np.stack(v) for v in zip(*probs, strict=True))


def to_qpsolvers(P, q, A, l, u):
    """l <= Ax <= u  ->  qpsolvers' (P, q, G, h, A_eq, b_eq) with G x <= h, A_eq x = b_eq."""
    P, q, A, l, u = (np.asarray(v, dtype=np.float64) for v in (P, q, A, l, u))
    fl, fu = np.isfinite(l), np.isfinite(u)
    eq = fl & fu & (np.abs(u - l) <= 1e-12 * np.maximum(1.0, np.abs(l)))
    up = fu & ~eq
    lo = fl & ~eq
    G = np.concatenate([A[up], -A[lo]])
    h = np.concatenate([u[up], -l[lo]])
    A_eq, b_eq = A[eq], l[eq]
    return (
        P,
        q,
        G if len(h) else None,
        h if len(h) else None,
        A_eq if len(b_eq) else None,
        b_eq if len(b_eq) else None,
    )
