"""The agents' QP solver seam (docs/design.md section 5).

Every local MPC solves, at each cooperative iteration,

    min_U  ½ Uᵀ P U + qᵀ U    subject to  lo <= U <= hi,

with P (n, n) SPD fixed when the solver is built (offline) and q (n,) new at every solve; U
are the input-block voltages [V]. `QPSolver` is everything `controllers.mpc.LocalMPC` uses of a
solver, and all it uses; `QP_SOLVERS` names every solver by its ``--solver`` name, and
`make_qp_solver` is the one place that builds one. A new solver (e.g. a library's) is a class
with `QPSolver`'s ``solve`` returning a `QPResult` and one entry in `QP_SOLVERS`.
"""
from __future__ import annotations

import functools
from typing import Callable, Protocol, runtime_checkable

import numpy as np

from controllers.boxqp import BoxQP, QPResult, QPStatus

__all__ = ["QPSolver", "QP_SOLVERS", "make_qp_solver", "QPResult", "QPStatus"]


@runtime_checkable
class QPSolver(Protocol):
    """A box-QP solver built once for (P, lo, hi)."""

    def solve(self, q: np.ndarray, warm_start: np.ndarray | None = None) -> QPResult:
        """The minimiser for the linear term q (n,): a `QPResult` whose ``u`` is inside the box
        and whose ``status`` says whether it is verified; ``active`` (n,) int8 (−1 lower, 0
        free, +1 upper) may be passed back as the next solve's ``warm_start``."""


#: ``--solver`` name -> factory(P, lo, hi) -> QPSolver, the default first.
QP_SOLVERS: dict[str, Callable[..., QPSolver]] = {
    method: functools.partial(BoxQP, method=method) for method in BoxQP.METHODS}


def make_qp_solver(name: str, P: np.ndarray, lo, hi) -> QPSolver:
    """The solver ``name`` (a key of `QP_SOLVERS`) for P (n, n) and the bounds lo, hi [V]
    (scalars or (n,))."""
    if name not in QP_SOLVERS:
        raise ValueError(f"QP solver must be one of {tuple(QP_SOLVERS)}, not {name!r}")
    return QP_SOLVERS[name](P, lo, hi)
