"""PublicOsqp: OSQP through its public API only; a rebuild after a failure leaves nothing of the failed state."""

import numpy as np
import osqp
import scipy.sparse as sp

from controller_svc.core.qp import SOLVED, PublicOsqp


def _problem():
    p = sp.csc_matrix(np.array([[4.0, 1.0], [0.0, 2.0]]))
    a = sp.csc_matrix(np.array([[1.0, 1.0], [1.0, 0.0], [0.0, 1.0]]))
    return p, np.array([1.0, 1.0]), a, np.array([1.0, 0.0, 0.0]), np.array([1.0, 0.7, 0.7])


SETTINGS = dict(verbose=False, polishing=False, warm_starting=True, eps_abs=1e-6, eps_rel=1e-6)


def test_matches_the_plain_wrapper():
    public = osqp.OSQP()
    public.setup(*_problem(), **SETTINGS)
    wrapped = PublicOsqp(*_problem(), **SETTINGS)
    rng = np.random.default_rng(0)
    for _ in range(30):
        q = rng.normal(size=2)
        lo = np.array([rng.uniform(0.5, 1.0), -np.inf, 0.0])
        up = np.array([lo[0], rng.uniform(0.3, 1.0), np.inf])
        px = np.array([4.0, 1.0, 2.0]) * rng.uniform(0.5, 2.0)
        public.update(q=q, l=lo, u=up, Px=px)
        wrapped.update(q=q, l=lo, u=up, Px=px)
        res = public.solve(raise_error=False)
        status, iters, x = wrapped.solve()
        assert (status, iters) == (int(res.info.status_val), int(res.info.iter))
        assert np.array_equal(x, res.x)


def test_rebuild_recovers_from_poisoned_data():
    qp = PublicOsqp(*_problem(), **SETTINGS)
    _, q, _, lo, up = _problem()
    qp.update(q=np.array([np.nan, 1.0]), l=lo, u=up)
    assert qp.solve().status != SOLVED
    qp.rebuild()
    qp.update(q=q, l=lo, u=up)
    status, _, x = qp.solve()
    assert status == SOLVED and qp.rebuilds == 1
    assert np.allclose(x, [0.3, 0.7], atol=1e-4)
