"""OSQP's `update` and `solve` for the per-cycle QPs, without the Python wrapper's bookkeeping.

`osqp.OSQP.update` caches every vector for its derivative support and `solve` copies the whole info struct
into a namespace each call; at 100 Hz with a 4-variable QP that was about a quarter of the allocation's cost. This
calls the extension object the wrapper holds with the same arguments (bounds clamped to ±OSQP_INFTY as
the wrapper does), so the solver sees identical data and returns identical results. If a future osqp
release drops that object, the public API is used.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
import osqp


class QpResult(NamedTuple):
    status: int
    iterations: int
    x: np.ndarray | None


class FastOsqp:
    def __init__(self, solver: osqp.OSQP) -> None:
        self._solver = solver
        ext = getattr(solver, "_solver", None)
        self._ext = ext if all(hasattr(ext, a) for a in ("update_data_vec", "update_data_mat", "solve")) else None
        self._inf = solver.constant("OSQP_INFTY")

    def update(self, *, q: np.ndarray, l: np.ndarray, u: np.ndarray,  # noqa: E741 (OSQP's names)
               Px: np.ndarray | None = None, Ax: np.ndarray | None = None) -> None:
        ext = self._ext
        if ext is None:
            kw = {k: v for k, v in (("Px", Px), ("Ax", Ax)) if v is not None}
            self._solver.update(q=q, l=l, u=u, **kw)
            return
        ext.update_data_vec(q=q, l=np.maximum(l, -self._inf), u=np.minimum(u, self._inf))
        if Px is not None or Ax is not None:
            ext.update_data_mat(P_x=Px, P_i=None, A_x=Ax, A_i=None)

    def update_finite_bounds(self, *, q: np.ndarray, l: np.ndarray, u: np.ndarray,  # noqa: E741
                             Px: np.ndarray) -> None:
        """``update`` for bounds the caller guarantees finite and within ±OSQP_INFTY (the allocation's boxes):
        the clamp is then the identity and is skipped (two ufunc calls a cycle)."""
        ext = self._ext
        if ext is None:
            self._solver.update(q=q, l=l, u=u, Px=Px)
            return
        ext.update_data_vec(q=q, l=l, u=u)
        ext.update_data_mat(P_x=Px, P_i=None, A_x=None, A_i=None)

    def solve(self) -> QpResult:
        ext = self._ext
        if ext is None:
            res = self._solver.solve(raise_error=False)
            return QpResult(int(res.info.status_val), int(res.info.iter), res.x)
        ext.solve()
        info = ext.info
        return QpResult(int(info.status_val), int(info.iter), ext.solution.x)
