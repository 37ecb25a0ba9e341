"""FastOsqp drives the OSQP extension directly; it must give what the public wrapper gives, bit for bit."""

import numpy as np
import osqp
import scipy.sparse as sp

from controller_svc.core.qp import FastOsqp


def _solver() -> osqp.OSQP:
    s = osqp.OSQP()
    p = sp.csc_matrix(np.array([[4.0, 1.0], [0.0, 2.0]]))
    a = sp.csc_matrix(np.array([[1.0, 1.0], [1.0, 0.0], [0.0, 1.0]]))
    s.setup(p, np.array([1.0, 1.0]), a, np.array([1.0, 0.0, 0.0]), np.array([1.0, 0.7, 0.7]),
            verbose=False, polishing=False, warm_starting=True, eps_abs=1e-6, eps_rel=1e-6)
    return s


def test_fast_path_matches_the_wrapper():
    public, fast = _solver(), FastOsqp(_solver())
    assert fast._ext is not None  # the extension object is there to use in this osqp release
    rng = np.random.default_rng(0)
    for _ in range(30):
        q = rng.normal(size=2)
        lo = np.array([rng.uniform(0.5, 1.0), -np.inf, 0.0])
        up = np.array([lo[0], rng.uniform(0.3, 1.0), np.inf])
        px = np.array([4.0, 1.0, 2.0]) * rng.uniform(0.5, 2.0)
        public.update(q=q, l=lo, u=up, Px=px)
        fast.update(q=q, l=lo, u=up, Px=px)
        res = public.solve(raise_error=False)
        status, iters, x = fast.solve()
        assert (status, iters) == (int(res.info.status_val), int(res.info.iter))
        assert np.array_equal(x, res.x)


def test_falls_back_to_the_public_api():
    fast = FastOsqp(_solver())
    fast._ext = None
    fast.update(q=np.array([1.0, 1.0]), l=np.array([1.0, 0.0, 0.0]), u=np.array([1.0, 0.7, 0.7]))
    status, _, x = fast.solve()
    assert status == int(osqp.SolverStatus.OSQP_SOLVED)
    assert np.allclose(x, [0.3, 0.7], atol=1e-4)
