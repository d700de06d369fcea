"""Problem generators and reference checks shared by the QP tests (test_qp*.py, test_golden.py).

Random QPs in OSQP form (``l <= Ax <= u``), float64 numpy; padding into fixed-shape buckets
(free variables and free rows), infeasible and unbounded variants, and the comparison with
qpsolvers' references.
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
    """``count`` problems of shape (n, m) stacked on a leading axis (the QP benchmark's)."""
    rng = np.random.default_rng(seed)
    probs = [random_feasible_qp(rng, n, m, **kw) for _ in range(count)]
    return tuple(np.stack(v) for v in zip(*probs, strict=True))


def pad_qp(P, q, A, l, u, N, M):
    """Pad to (N, M): free variables (P = I, q = 0) and free rows (0 <= +-inf)."""
    n, m = q.size, l.size
    Pp = np.eye(N)
    Pp[:n, :n] = P
    qp = np.zeros(N)
    qp[:n] = q
    Ap = np.zeros((M, N))
    Ap[:m, :n] = A
    lp = np.full(M, -np.inf)
    up = np.full(M, np.inf)
    lp[:m], up[:m] = l, u
    return Pp, qp, Ap, lp, up


def stack(problems):
    """A list of problem tuples as one tuple of arrays with a leading batch axis."""
    return tuple(np.stack(v) for v in zip(*problems, strict=True))


def bucket_problems(seed, count, N, M, n_min):
    """``count`` random feasible QPs (n in n_min..N, m in n/2..2n) padded to (N, M); returns
    ``(problems, sizes)``."""
    rng = np.random.default_rng(seed)
    probs, sizes = [], []
    for _ in range(count):
        n = int(rng.integers(n_min, N + 1))
        m = int(rng.integers(n // 2, 2 * n + 1))
        probs.append(pad_qp(*random_feasible_qp(rng, n, m), N, M))
        sizes.append((n, m))
    return stack(probs), sizes


def infeasible_batch(seed, count, N=12, M=24):
    """Primal-infeasible (two contradicting rows) and dual-infeasible (a flat, unbounded
    direction) problems built from random feasible ones, padded to (N, M)."""
    rng = np.random.default_rng(seed)
    prim, dual = [], []
    for _ in range(count):
        n = int(rng.integers(6, N + 1))
        P, q, A, l, u = random_feasible_qp(rng, n, n)
        a = rng.standard_normal(n)
        A2 = np.vstack([A, a, a])
        lo = rng.uniform(1.0, 2.0)
        l2 = np.concatenate([l, [-np.inf, lo]])
        u2 = np.concatenate([u, [lo - rng.uniform(0.5, 1.0), np.inf]])
        prim.append(pad_qp(P, q, A2, l2, u2, N, M))
        # dual infeasible: P loses one direction d, no row restricts d, q'd < 0
        d = rng.standard_normal(n)
        d /= np.linalg.norm(d)
        Pd = (np.eye(n) - np.outer(d, d)) @ P @ (np.eye(n) - np.outer(d, d))
        Ad = A - np.outer(A @ d, d)  # rows orthogonal to d
        qd = q - (q @ d + 1.0) * d
        dual.append(pad_qp(Pd, qd, Ad, l, u, N, M))
    return stack(prim), stack(dual)


def box_problems(seed=21, count=40, n=12):
    """Box QPs ``lb <= x <= ub`` (P from random_feasible_qp, some bounds infinite)."""
    rng = np.random.default_rng(seed)
    P = np.stack([random_feasible_qp(rng, n, 1)[0] for _ in range(count)])
    q = 10.0 * rng.standard_normal((count, n))
    lb = -rng.uniform(0.1, 1.0, (count, n))
    ub = rng.uniform(0.1, 1.0, (count, n))
    lb[:, :2] = -np.inf
    ub[:, 2:4] = np.inf
    return P, q, lb, ub
