"""Physics-guided multilevel substructuring (docs/design.md section 4, paper eqs. 19–26).

What this module holds:

- ``schur_complement``, ``condense_load``, ``recover_interior``: static
  condensation of one subsystem, partitioned into boundary (b) and interior (s)
  DOFs (eqs. 19–22).
- ``DecompositionTree``: level 1 = the substructures 1..S (their DOF sets),
  levels 2..L = groups of level-1 ids, the last level the whole structure;
  regions, level-1 adjacency, validation.
- ``MultilevelCondensation``: the level-by-level condensation of
  Σ_s K_sub[s] (and optionally Σ_s M_sub[s]) over the tree onto a set of kept
  DOFs (eqs. 23–24), with the load condensation (Tᵀ F), the top-level solve
  (eq. 25) and the back substitution (eq. 26).
- ``multilevel_solve``: K x = F solved that way, equal to a direct sparse solve
  to round-off.
- ``guyan_reduce_direct`` and ``guyan_reduce_multilevel``: static (Guyan)
  reduction ``T = [I; −K_ss⁻¹K_sb]``, ``K_r = TᵀKT``, ``M_r = TᵀMT`` onto
  retained DOFs, once directly on the global matrices and once the
  physics-guided way; the two agree to round-off.

Units: matrices and vectors are over the FE model's free DOFs (w [m], θx, θy
[rad]); stiffness-like matrices (K, K̄) in N/m, N/rad, N·m/rad blocks,
mass-like in kg, kg·m, kg·m²; loads in N, N·m; all float64. Every stiffness
passed here must be symmetric, and positive definite on each interior block.

Multilevel conventions: at level 1 a DOF of substructure s is *boundary* if
another (included) substructure also touches it or if it is kept; else it is
*interior* and condensed within s alone. At level l ≥ 2 each group assembles
its children's Schur complements (eq. 24); a DOF is boundary if another group
of that level holds it or if it is kept. At the top every DOF not kept is
interior. A load F is split among the level-1 substructures by giving each DOF
to the lowest-numbered included substructure that touches it (the split sums
to F exactly, no rounding).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np
import scipy.linalg as la
import scipy.sparse as sp
import scipy.sparse.linalg as spla

__all__ = [
    "SubstructuringError",
    "TreeError",
    "InteriorFactor",
    "check_symmetric",
    "schur_complement",
    "condense_load",
    "recover_interior",
    "condense_mass",
    "DecompositionTree",
    "MultilevelCondensation",
    "multilevel_solve",
    "guyan_reduce_direct",
    "guyan_reduce_multilevel",
]

_SYM_RTOL = 1e-10


class SubstructuringError(ValueError):
    """A matrix, index set or load given to the substructuring is invalid."""


class TreeError(SubstructuringError):
    """The decomposition tree is not a valid nested partition of 1..S."""


# --------------------------------------------------------------------------
# single-subsystem condensation (eqs. 19–22)
# --------------------------------------------------------------------------

def _index_array(idx, n: int, name: str) -> np.ndarray:
    """Validate a 1-D array of distinct indices into range(n)."""
    a = np.asarray(idx)
    if a.size == 0:
        return np.zeros(0, dtype=np.int64)
    if a.ndim != 1 or not np.issubdtype(a.dtype, np.integer):
        raise SubstructuringError(f"{name} must be a 1-D integer index array, got shape {a.shape} dtype {a.dtype}")
    a = a.astype(np.int64)
    if a.min() < 0 or a.max() >= n:
        raise SubstructuringError(f"{name} has indices outside 0..{n - 1}")
    if np.unique(a).size != a.size:
        raise SubstructuringError(f"{name} has repeated indices")
    return a


def _check_partition(n: int, boundary, interior) -> tuple[np.ndarray, np.ndarray]:
    b = _index_array(boundary, n, "boundary")
    s = _index_array(interior, n, "interior")
    mark = np.zeros(n, dtype=np.int8)
    mark[b] += 1
    mark[s] += 1
    if np.any(mark != 1):
        raise SubstructuringError(
            f"boundary ({b.size}) and interior ({s.size}) must partition the {n} DOFs of K: "
            f"{int(np.sum(mark == 0))} missing, {int(np.sum(mark == 2))} in both")
    return b, s


def _check_square_symmetric(K, name: str) -> None:
    if K.ndim != 2 or K.shape[0] != K.shape[1]:
        raise SubstructuringError(f"{name} must be square, got shape {K.shape}")
    if sp.issparse(K):
        scale = abs(K).max() if K.nnz else 0.0
        asym = abs(K - K.T).max() if K.nnz else 0.0
    else:
        scale = np.abs(K).max() if K.size else 0.0
        asym = np.abs(K - K.T).max() if K.size else 0.0
    if not np.isfinite(scale):
        raise SubstructuringError(f"{name} has non-finite entries")
    if asym > _SYM_RTOL * max(scale, np.finfo(float).tiny):
        raise SubstructuringError(f"{name} is not symmetric (max |K − Kᵀ| = {asym:.3g}, max |K| = {scale:.3g})")


def check_symmetric(A, name: str = "K") -> None:
    """Raise SubstructuringError unless A (sparse or dense) is square, finite and symmetric (rtol 1e-10)."""
    _check_square_symmetric(A, name)


def _factorize(K_ss, what: str) -> Callable[[np.ndarray], np.ndarray]:
    """Factorise an SPD interior block once; return rhs ↦ K_ss⁻¹ rhs.

    Sparse blocks: SuperLU in symmetric mode (scipy has no sparse Cholesky);
    dense blocks: Cholesky. A singular or indefinite block raises
    SubstructuringError naming ``what``.
    """
    n = K_ss.shape[0]
    if n == 0:
        return lambda rhs: np.zeros_like(np.asarray(rhs, dtype=float))
    if sp.issparse(K_ss):
        try:
            lu = spla.splu(sp.csc_matrix(K_ss), permc_spec="MMD_AT_PLUS_A",
                           diag_pivot_thresh=0.0, options=dict(SymmetricMode=True))
        except RuntimeError as exc:
            raise SubstructuringError(
                f"interior stiffness of {what} is singular ({exc}); is the subsystem "
                "attached to the support or to a boundary?") from exc
        diag = lu.U.diagonal()
        if not np.all(np.isfinite(diag)) or np.any(diag <= 0.0):
            raise SubstructuringError(
                f"interior stiffness of {what} is not positive definite; is the subsystem "
                "attached to the support or to a boundary?")

        def solve(rhs):
            # column by column: SuperLU's block solve calls threaded BLAS-3 kernels that were
            # measured ~25× slower than this loop on oversubscribed cores (and ≤ 1.5× faster idle)
            rhs = np.asarray(rhs, dtype=float)
            if rhs.ndim == 1:
                return lu.solve(rhs)
            out = np.empty(rhs.shape)
            for j in range(rhs.shape[1]):
                out[:, j] = lu.solve(np.ascontiguousarray(rhs[:, j]))
            return out
        return solve
    try:
        cf = la.cho_factor(np.asarray(K_ss, dtype=float), lower=False, check_finite=False)
    except la.LinAlgError as exc:
        raise SubstructuringError(
            f"interior stiffness of {what} is not positive definite ({exc}); is the subsystem "
            "attached to the support or to a boundary?") from exc
    return lambda rhs: la.cho_solve(cf, np.asarray(rhs, dtype=float), check_finite=False)


def _block(K, rows: np.ndarray, cols: np.ndarray):
    """K[rows][:, cols], sparse stays sparse (CSR), dense stays dense."""
    if sp.issparse(K):
        return K[rows, :][:, cols]
    return K[np.ix_(rows, cols)]


def _dense(A) -> np.ndarray:
    return A.toarray() if sp.issparse(A) else np.asarray(A, dtype=float)


@dataclass(frozen=True, eq=False)
class InteriorFactor:
    """Factorised interior block of one subsystem (eqs. 20, 22).

    ``boundary`` (nb,), ``interior`` (ns,) index the subsystem's matrix;
    ``solve(rhs)`` applies K_ss⁻¹ to (ns,) or (ns, k); ``X`` (ns, nb) is
    K_ss⁻¹ K_sb, so T = [I; −X] and, K being symmetric, K_bs K_ss⁻¹ = Xᵀ.
    """

    boundary: np.ndarray
    interior: np.ndarray
    solve: Callable[[np.ndarray], np.ndarray]
    X: np.ndarray


def _condense(K, b: np.ndarray, s: np.ndarray, what: str) -> tuple[np.ndarray, InteriorFactor]:
    """K* = K_bb − K_bs K_ss⁻¹ K_sb (eq. 22) with the factor; no validation."""
    solve = _factorize(_block(K, s, s), what)
    K_sb = _dense(_block(K, s, b))
    X = solve(K_sb) if s.size and b.size else np.zeros((s.size, b.size))
    X = np.asarray(X, dtype=float).reshape(s.size, b.size)
    K_star = _dense(_block(K, b, b)) - _block(K, b, s) @ X
    K_star = 0.5 * (K_star + K_star.T)
    return np.asarray(K_star), InteriorFactor(b, s, solve, X)


def schur_complement(K, boundary, interior) -> tuple[np.ndarray, InteriorFactor]:
    """Schur complement of a subsystem onto its boundary DOFs (eq. 22).

    K* = K_bb − K_bs K_ss⁻¹ K_sb, with one sparse factorisation of K_ss.

    K: (n, n) symmetric, sparse or dense, SPD on the interior block (N/m etc.).
    boundary (nb,), interior (ns,): index arrays partitioning range(n); K* is in
    ``boundary`` order. Returns (K_star (nb, nb) dense, InteriorFactor).
    """
    _check_square_symmetric(K, "K")
    b, s = _check_partition(K.shape[0], boundary, interior)
    return _condense(K, b, s, "the subsystem")


def _as_load(F, n: int, name: str = "F") -> np.ndarray:
    F = np.asarray(F, dtype=float)
    if F.ndim not in (1, 2) or F.shape[0] != n:
        raise SubstructuringError(f"{name} must have shape ({n},) or ({n}, k), got {F.shape}")
    if not np.all(np.isfinite(F)):
        raise SubstructuringError(f"{name} has non-finite entries")
    return F


def condense_load(K, F, boundary, interior, factor: InteriorFactor | None = None) -> np.ndarray:
    """Condensed load on the boundary (eq. 22): F* = F_b − K_bs K_ss⁻¹ F_s.

    K (n, n) symmetric; F (n,) or (n, k) load [N, N·m] in K's numbering;
    boundary/interior as for ``schur_complement``; ``factor`` from it (or
    None: factorise here). Returns (nb,) or (nb, k).
    """
    _check_square_symmetric(K, "K")
    b, s = _check_partition(K.shape[0], boundary, interior)
    F = _as_load(F, K.shape[0])
    solve = factor.solve if factor is not None else _factorize(_block(K, s, s), "the subsystem")
    if s.size == 0:
        return F[b].copy()
    return F[b] - _block(K, b, s) @ solve(F[s])


def condense_mass(M, factor: InteriorFactor) -> np.ndarray:
    """Guyan-condensed mass of a subsystem (docs/design.md section 4): M* = T_sᵀ M T_s.

    T_s = [I; −X] with X = K_ss⁻¹K_sb from ``factor`` (``schur_complement`` of
    the stiffness); M (n, n) symmetric, same partition [kg, kg·m, kg·m²].
    Returns (nb, nb) dense, in ``factor.boundary`` order.
    """
    _check_square_symmetric(M, "M")
    n = factor.boundary.size + factor.interior.size
    if M.shape[0] != n:
        raise SubstructuringError(f"M has shape {M.shape}, the factor's partition has {n} DOFs")
    return _mass_condense(M, factor.boundary, factor.interior, factor.X)


def recover_interior(K, F, x_b, boundary, interior, factor: InteriorFactor | None = None) -> np.ndarray:
    """Interior displacements from the boundary ones (eq. 20).

    x_s = K_ss⁻¹ (F_s − K_sb x_b). K (n, n); F (n,) or (n, k) [N, N·m];
    x_b (nb,) or (nb, k) [m, rad] in ``boundary`` order. Returns (ns,) or (ns, k).
    """
    _check_square_symmetric(K, "K")
    b, s = _check_partition(K.shape[0], boundary, interior)
    F = _as_load(F, K.shape[0])
    x_b = np.asarray(x_b, dtype=float)
    if x_b.shape[0] != b.size or x_b.ndim != F.ndim:
        raise SubstructuringError(f"x_b must have shape ({b.size},) or ({b.size}, k) matching F, got {x_b.shape}")
    solve = factor.solve if factor is not None else _factorize(_block(K, s, s), "the subsystem")
    if s.size == 0:
        return np.zeros((0,) + F.shape[1:])
    return solve(F[s] - _block(K, s, b) @ x_b)


# --------------------------------------------------------------------------
# decomposition tree (docs/design.md section 4)
# --------------------------------------------------------------------------

def _touched_dofs(A) -> np.ndarray:
    """Indices of rows or columns holding a nonzero of sparse A (ascending)."""
    A = sp.coo_matrix(A)
    nz = A.data != 0
    return np.unique(np.concatenate([A.row[nz], A.col[nz]])).astype(np.int64)


class DecompositionTree:
    """Nested decomposition of a structure into subsystems (docs/design.md section 4).

    Level 1: substructures 1..S, substructure s owning the DOF set
    ``dofs(s)``. Levels 2..L: ``levels[l-2]`` is a tuple of groups of level-1
    ids; each level partitions 1..S and each of its groups is a union of groups
    of the level below. The last level is one group holding every substructure;
    if the given levels do not end so (or are empty, S > 1), such a top level
    is appended. Level 1's groups are the singletons (s,).
    """

    def __init__(self, dof_sets: Sequence, levels: Sequence = (), n_dof: int | None = None):
        S = len(dof_sets)
        if S == 0:
            raise TreeError("a decomposition needs at least one substructure")
        sets = []
        for k, d in enumerate(dof_sets, start=1):
            a = np.unique(np.asarray(d, dtype=np.int64).ravel())
            if a.size == 0:
                raise TreeError(f"substructure {k} touches no DOF")
            if a[0] < 0:
                raise TreeError(f"substructure {k} has negative DOF indices")
            a.setflags(write=False)
            sets.append(a)
        n = int(max(a[-1] for a in sets)) + 1 if n_dof is None else int(n_dof)
        count = np.zeros(n, dtype=np.int64)
        for k, a in enumerate(sets, start=1):
            if a[-1] >= n:
                raise TreeError(f"substructure {k} has DOF indices beyond n_dof = {n}")
            count[a] += 1
        if np.any(count == 0):
            missing = np.flatnonzero(count == 0)
            raise TreeError(f"{missing.size} DOFs are touched by no substructure (first: {missing[:5].tolist()}); "
                            "every free DOF must belong to a substructure")
        self._n = n
        self._sets = tuple(sets)
        self._S = S
        self._levels = self._validate_levels(levels, S)
        # level-1 adjacency: substructures sharing DOFs
        inc = sp.csr_matrix((np.ones(sum(a.size for a in sets)),
                             (np.concatenate(sets), np.repeat(np.arange(S), [a.size for a in sets]))),
                            shape=(n, S))
        adj = (inc.T @ inc).toarray() > 0
        np.fill_diagonal(adj, False)
        self._adj = adj
        shared = np.flatnonzero(count > 1)
        shared.setflags(write=False)
        self._shared = shared

    @staticmethod
    def _validate_levels(levels, S: int) -> tuple:
        full = tuple(range(1, S + 1))
        below = tuple((s,) for s in full)
        out = []
        for li, level in enumerate(levels, start=2):
            try:
                groups = [tuple(int(x) for x in g) for g in level]
            except TypeError as exc:
                raise TreeError(f"level {li} must be a sequence of groups of substructure ids") from exc
            if not groups:
                raise TreeError(f"level {li} has no groups")
            seen: dict[int, int] = {}
            for gi, g in enumerate(groups):
                if not g:
                    raise TreeError(f"level {li} group {gi + 1} is empty")
                for x in g:
                    if not 1 <= x <= S:
                        raise TreeError(f"level {li} group {g} has id {x} outside 1..{S}")
                    if x in seen:
                        raise TreeError(f"level {li}: substructure {x} is in more than one group")
                    seen[x] = gi
            if len(seen) != S:
                missing = sorted(set(full) - set(seen))
                raise TreeError(f"level {li} does not cover substructures {missing}; each level must partition 1..{S}")
            groups = [tuple(sorted(g)) for g in groups]
            for g in groups:
                gs = set(g)
                for c in below:
                    cs = set(c)
                    if cs & gs and not cs <= gs:
                        raise TreeError(f"level {li} group {g} splits the level-{li - 1} group {c}; "
                                        "each group must be a union of groups of the level below")
            groups = tuple(sorted(groups))
            out.append(groups)
            below = groups
        if S > 1 and (not out or len(out[-1]) != 1):
            out.append((full,))
        return tuple(out)

    @classmethod
    def from_matrices(cls, K_subs: Sequence, levels: Sequence = ()) -> "DecompositionTree":
        """Tree whose substructure s owns the DOFs touched by K_subs[s-1] ((n, n) sparse)."""
        if not K_subs:
            raise TreeError("no substructure matrices given")
        n = K_subs[0].shape[0]
        for k, Ks in enumerate(K_subs, start=1):
            if Ks.shape != (n, n):
                raise TreeError(f"K_sub[{k}] has shape {Ks.shape}, expected ({n}, {n})")
        return cls([_touched_dofs(Ks) for Ks in K_subs], levels, n_dof=n)

    @classmethod
    def from_model(cls, model) -> "DecompositionTree":
        """Tree of a ReflectorModel: level 1 from ``K_sub``, higher levels from ``levels``."""
        return cls.from_matrices(model.K_sub, model.levels)

    # -- queries -----------------------------------------------------------
    @property
    def n_substructures(self) -> int:
        return self._S

    @property
    def n_dof(self) -> int:
        return self._n

    @property
    def n_levels(self) -> int:
        """Number of levels L, level 1 included; level L is the whole structure."""
        return 1 + len(self._levels)

    @property
    def shared_dofs(self) -> np.ndarray:
        """(n_shared,) DOFs touched by two or more substructures."""
        return self._shared

    def dofs(self, s: int) -> np.ndarray:
        """(n_s,) ascending DOF indices of level-1 substructure s (read-only)."""
        self._check_id(s)
        return self._sets[s - 1]

    def resolve_level(self, level) -> int:
        """Level number 1..L from an int, a digit string, or "top"."""
        if isinstance(level, str):
            if level.strip().lower() == "top":
                return self.n_levels
            try:
                level = int(level)
            except ValueError:
                raise TreeError(f"level must be 1..{self.n_levels} or 'top', got {level!r}") from None
        if isinstance(level, (bool, np.bool_)) or not isinstance(level, (int, np.integer)):
            raise TreeError(f"level must be 1..{self.n_levels} or 'top', got {level!r}")
        if not 1 <= int(level) <= self.n_levels:
            raise TreeError(f"level {level} outside 1..{self.n_levels}")
        return int(level)

    def groups(self, level) -> tuple:
        """Groups of level-1 ids at ``level`` (1..L or "top"), each an ascending tuple."""
        lv = self.resolve_level(level)
        if lv == 1:
            return tuple((s,) for s in range(1, self._S + 1))
        return self._levels[lv - 2]

    def region(self, agent_id: int, level) -> tuple:
        """Level-1 ids of the level-``level`` group that contains substructure ``agent_id``."""
        self._check_id(agent_id)
        for g in self.groups(level):
            if agent_id in g:
                return g
        raise AssertionError("validated levels partition 1..S")  # pragma: no cover

    def neighbors(self, agent_id: int) -> tuple:
        """Level-1 ids of the substructures sharing DOFs with ``agent_id`` (itself excluded)."""
        self._check_id(agent_id)
        return tuple(int(t) + 1 for t in np.flatnonzero(self._adj[agent_id - 1]))

    def _check_id(self, s) -> None:
        if isinstance(s, (bool, np.bool_)) or not isinstance(s, (int, np.integer)) or not 1 <= s <= self._S:
            raise TreeError(f"substructure/agent id must be an int in 1..{self._S}, got {s!r}")

    def restricted_levels(self, members: Sequence[int]) -> tuple:
        """Levels 2..L restricted to ``members``: each group ∩ members, empties dropped.

        Returns one tuple of groups per level; the last is (members,).
        """
        ms = set(int(m) for m in members)
        for m in ms:
            self._check_id(m)
        out = []
        for level in self._levels:
            gs = tuple(tuple(x for x in g if x in ms) for g in level)
            out.append(tuple(g for g in gs if g))
        if not out or len(out[-1]) != 1:
            out.append((tuple(sorted(ms)),))
        return tuple(out)


# --------------------------------------------------------------------------
# multilevel condensation (eqs. 23–26)
# --------------------------------------------------------------------------

@dataclass(frozen=True, eq=False)
class _Node:
    """One subsystem of the multilevel tree after condensation.

    ``dofs`` (nd,) global DOFs of its assembled matrix (ascending); ``b``/``i``
    positions into ``dofs`` of its boundary/interior DOFs; ``X`` (ni, nb) =
    K_ii⁻¹ K_ib; ``K_star``/``M_star`` (nb, nb) its condensed matrices;
    ``children`` and ``child_pos`` (positions of each child's boundary DOFs in
    ``dofs``); level-1 nodes have no children.
    """

    level: int
    members: tuple
    dofs: np.ndarray
    b: np.ndarray
    i: np.ndarray
    solve: Callable
    X: np.ndarray
    K_star: np.ndarray
    M_star: np.ndarray | None
    children: tuple = ()
    child_pos: tuple = ()

    @property
    def boundary_dofs(self) -> np.ndarray:
        return self.dofs[self.b]


def _mass_condense(M, b, i, X) -> np.ndarray:
    """M* = T_sᵀ M T_s with T_s = [I; −X] (docs/design.md section 4), (nb, nb)."""
    W = np.asarray(_block(M, b, i) @ X)          # M_bs X, (nb, nb)
    Mstar = _dense(_block(M, b, b)) - W - W.T + X.T @ np.asarray(_block(M, i, i) @ X)
    return 0.5 * (Mstar + Mstar.T)


def _split(dofs: np.ndarray, boundary_mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    on_b = boundary_mask[dofs]
    return np.flatnonzero(on_b), np.flatnonzero(~on_b)


def _level1_node(s: int, dofs: np.ndarray, boundary_mask: np.ndarray, K_sub, M_sub) -> _Node:
    """Condense substructure s's interior on its own (eq. 22, level 1)."""
    Ks = K_sub[dofs, :][:, dofs].tocsr()
    b, i = _split(dofs, boundary_mask)
    K_star, f = _condense(Ks, b, i, f"level-1 substructure {s}")
    M_star = None
    if M_sub is not None:
        Ms = M_sub[dofs, :][:, dofs].tocsr()
        M_star = _mass_condense(Ms, b, i, f.X)
    return _Node(1, (s,), dofs, b, i, f.solve, f.X, K_star, M_star)


def _group_node(level: int, members: tuple, children: Sequence[_Node], boundary_mask: np.ndarray,
                with_mass: bool) -> _Node:
    """Assemble the children's Schur complements (eq. 24) and condense the group's interior."""
    dofs = np.unique(np.concatenate([c.boundary_dofs for c in children]))
    nd = dofs.size
    Kg = np.zeros((nd, nd))
    Mg = np.zeros((nd, nd)) if with_mass else None
    pos_list = []
    for c in children:
        pos = np.searchsorted(dofs, c.boundary_dofs)
        ix = np.ix_(pos, pos)
        Kg[ix] += c.K_star
        if with_mass:
            Mg[ix] += c.M_star
        pos_list.append(pos)
    b, i = _split(dofs, boundary_mask)
    K_star, f = _condense(Kg, b, i, f"level-{level} subsystem {members}")
    M_star = _mass_condense(Mg, b, i, f.X) if with_mass else None
    return _Node(level, members, dofs, b, i, f.solve, f.X, K_star, M_star, tuple(children), tuple(pos_list))


class MultilevelCondensation:
    """Σ_s K_sub[s] (and Σ_s M_sub[s]) condensed level by level onto ``keep``.

    Eqs. 22–24: each level-1 substructure's interior is condensed on its own,
    the Schur complements are assembled into the level-2 groups, whose
    interiors are condensed, and so on up to the top, where only the kept DOFs
    remain. With ``keep`` empty the top interior is everything and ``solve``
    is eqs. 25–26. Mathematically this is the Guyan reduction onto ``keep``:
    ``K = TᵀKT``, ``M = TᵀMT``, ``reduce_load(F) = TᵀF``, ``expand(x_r) = T x_r``
    with T = [I; −K_ss⁻¹K_sb] (never formed).

    K_subs, M_subs: sequences of S (n, n) sparse symmetric matrices in global
    numbering (index s-1 for substructure s); tree: the DecompositionTree;
    keep (nk,) distinct global DOFs, the order of the reduced matrices;
    members: level-1 ids to include (default all: the whole structure); with a
    subset, only those substructures' elements count and DOFs shared with
    excluded substructures are free (condensed like interior ones);
    level1_extra: DOFs additionally kept at level 1 (condensed at level 2 if
    not in ``keep``; exact either way, it only lets level-1 work be shared
    through ``level1_cache``, a dict this object reads and fills: share it only
    between condensations of the same K_subs and M_subs).

    Attributes: ``K`` (nk, nk), ``M`` (nk, nk) or None, ``keep`` (nk,),
    ``dofs`` (nd,) the DOFs of the included substructures, ``levels`` tuple of
    tuples of nodes, level 1 first.
    """

    def __init__(self, K_subs: Sequence, tree: DecompositionTree, keep=(), members: Sequence[int] | None = None,
                 M_subs: Sequence | None = None, level1_extra=None, level1_cache: dict | None = None,
                 check_symmetry: bool = True):
        S, n = tree.n_substructures, tree.n_dof
        if len(K_subs) != S:
            raise SubstructuringError(f"{len(K_subs)} substructure matrices for a tree of {S} substructures")
        if M_subs is not None and len(M_subs) != S:
            raise SubstructuringError(f"{len(M_subs)} substructure mass matrices for a tree of {S} substructures")
        members = tuple(range(1, S + 1)) if members is None else tuple(sorted(set(int(m) for m in members)))
        if not members:
            raise SubstructuringError("members must name at least one substructure")
        for s in members:
            tree._check_id(s)
            for name, mats in (("K_sub", K_subs), ("M_sub", M_subs)):
                if mats is None:
                    continue
                A = mats[s - 1]
                if not sp.issparse(A) or A.shape != (n, n):
                    raise SubstructuringError(f"{name}[{s}] must be a sparse ({n}, {n}) matrix")
                if check_symmetry:
                    _check_square_symmetric(A, f"{name}[{s}]")
            if M_subs is not None:
                extra_m = np.setdiff1d(_touched_dofs(M_subs[s - 1]), tree.dofs(s))
                if extra_m.size:
                    raise SubstructuringError(f"M_sub[{s}] touches {extra_m.size} DOFs that K_sub[{s}] does not")
        keep = _index_array(keep, n, "keep")
        count = np.zeros(n, dtype=np.int64)
        for s in members:
            count[tree.dofs(s)] += 1
        outside = keep[count[keep] == 0]
        if outside.size:
            raise SubstructuringError(f"{outside.size} kept DOFs lie outside substructures {members} "
                                      f"(first: {outside[:5].tolist()})")
        self.tree = tree
        self.members = members
        self.n_dof = n
        self.keep = keep
        self.dofs = np.flatnonzero(count > 0)
        with_mass = M_subs is not None

        keep_mask = np.zeros(n, dtype=bool)
        keep_mask[keep] = True
        b1_mask = keep_mask | (count > 1)
        if level1_extra is not None:
            extra = np.asarray(level1_extra, dtype=np.int64)
            b1_mask[extra[(extra >= 0) & (extra < n)]] = True
            b1_mask &= count > 0

        # load ownership: each DOF's load goes to the lowest-numbered member touching it
        owner = np.zeros(n, dtype=np.int64)
        for s in reversed(members):
            owner[tree.dofs(s)] = s
        self._owned = {}

        nodes = {}
        level_nodes = []
        lvl = []
        for s in members:
            dofs = tree.dofs(s)
            bdofs = dofs[b1_mask[dofs]]
            key = (s, with_mass, bdofs.tobytes())
            node = level1_cache.get(key) if level1_cache is not None else None
            if node is None:
                node = _level1_node(s, dofs, b1_mask, K_subs[s - 1], None if M_subs is None else M_subs[s - 1])
                if level1_cache is not None:
                    level1_cache[key] = node
            nodes[(s,)] = node
            self._owned[s] = owner[dofs] == s
            lvl.append(node)
        level_nodes.append(tuple(lvl))

        restricted = tree.restricted_levels(members)
        for li, groups in enumerate(restricted, start=2):
            children_of = {g: [nodes[c] for c in nodes if set(c) <= set(g)] for g in groups}
            cnt = np.zeros(n, dtype=np.int64)
            group_dofs = {}
            for g in groups:
                gd = np.unique(np.concatenate([c.boundary_dofs for c in children_of[g]]))
                group_dofs[g] = gd
                cnt[gd] += 1
            top = li == len(restricted) + 1
            bmask = keep_mask if top else (keep_mask | (cnt > 1))
            new_nodes = {}
            for g in groups:
                new_nodes[g] = _group_node(li, g, children_of[g], bmask, with_mass)
            nodes = new_nodes
            level_nodes.append(tuple(nodes[g] for g in groups))
        (self._top,) = level_nodes[-1]
        self.levels = tuple(level_nodes)

        # the top node's boundary is `keep` in ascending order; reorder to `keep`'s order
        top_b = self._top.boundary_dofs
        self._order = np.searchsorted(top_b, keep) if keep.size else np.zeros(0, dtype=np.int64)
        ix = np.ix_(self._order, self._order)
        self.K = np.ascontiguousarray(self._top.K_star[ix])
        self.M = np.ascontiguousarray(self._top.M_star[ix]) if with_mass else None
        self._K_cho = None

    # -- loads and displacements -----------------------------------------
    def _forward(self, node: _Node, F: np.ndarray, store: dict) -> np.ndarray:
        """Condensed load of a node's boundary (eqs. 22, 24): f_b − Xᵀ f_i."""
        if node.level == 1:
            f = F[node.dofs] * self._owned[node.members[0]][:, None]
        else:
            f = np.zeros((node.dofs.size, F.shape[1]))
            for c, pos in zip(node.children, node.child_pos):
                f[pos] += self._forward(c, F, store)
        f_i = f[node.i]
        store[id(node)] = f_i
        return f[node.b] - node.X.T @ f_i

    def _backward(self, node: _Node, x_b: np.ndarray, store: dict, out: np.ndarray) -> None:
        """Back substitution (eq. 26): x_i = K_ii⁻¹ f_i − X x_b, then the children."""
        f_i = store.get(id(node)) if store else None
        x = np.empty((node.dofs.size, x_b.shape[1]))
        x[node.b] = x_b
        if node.i.size:
            xi = -node.X @ x_b
            if f_i is not None and np.any(f_i):
                xi += node.solve(f_i).reshape(xi.shape)
            x[node.i] = xi
        if node.level == 1:
            out[node.dofs] = x
        else:
            for c, pos in zip(node.children, node.child_pos):
                self._backward(c, x[pos], store, out)

    def reduce_load(self, F) -> np.ndarray:
        """Condensed load Tᵀ F onto ``keep`` (eqs. 22, 24; = F* per column).

        F: (n,) or (n, k) global load [N, N·m] (rows outside the included
        substructures are ignored). Returns (nk,) or (nk, k) in ``keep`` order.
        """
        F = _as_load(F, self.n_dof)
        F2 = F.reshape(self.n_dof, -1)
        fb = self._forward(self._top, F2, {})[self._order]
        return fb.reshape((self.keep.size,) + F.shape[1:])

    def expand(self, x_r, F=None) -> np.ndarray:
        """Full displacements from the kept ones by back substitution (eq. 26).

        x_r: (nk,) or (nk, k) kept-DOF displacements [m, rad] in ``keep`` order;
        F: optional (n,) / (n, k) load acting on the condensed DOFs (default
        none: x = T x_r). Returns (n,) or (n, k); zero outside ``dofs``.
        """
        x_r = np.asarray(x_r, dtype=float)
        if x_r.shape[0] != self.keep.size or x_r.ndim not in (1, 2):
            raise SubstructuringError(f"x_r must have shape ({self.keep.size},) or ({self.keep.size}, k), got {x_r.shape}")
        k = 1 if x_r.ndim == 1 else x_r.shape[1]
        store: dict = {}
        if F is not None:
            F = _as_load(F, self.n_dof)
            if F.reshape(self.n_dof, -1).shape[1] != k:
                raise SubstructuringError("F and x_r have different numbers of columns")
            self._forward(self._top, F.reshape(self.n_dof, -1), store)
        xb = np.empty((self.keep.size, k))
        xb[self._order] = x_r.reshape(self.keep.size, k)
        out = np.zeros((self.n_dof, k))
        self._backward(self._top, xb, store, out)
        return out.reshape((self.n_dof,) + x_r.shape[1:])

    def solve(self, F) -> np.ndarray:
        """x = K⁻¹F over the included substructures, multilevel (eqs. 24–26).

        F: (n,) or (n, k) load [N, N·m]. Returns (n,) or (n, k) [m, rad], zero
        outside ``dofs`` (with a subset of members, DOFs shared with excluded
        substructures are free).
        """
        F = _as_load(F, self.n_dof)
        F2 = F.reshape(self.n_dof, -1)
        store: dict = {}
        fb = self._forward(self._top, F2, store)
        if self.keep.size:
            if self._K_cho is None:
                self._K_cho = _factorize(self._top.K_star, "the kept DOFs")
            xb = self._K_cho(fb)
        else:
            xb = np.zeros((0, F2.shape[1]))
        out = np.zeros_like(F2)
        self._backward(self._top, xb, store, out)
        return out.reshape(F.shape)


def multilevel_solve(K_subs: Sequence, F, tree: DecompositionTree) -> np.ndarray:
    """Solve (Σ_s K_subs[s]) x = F by multilevel substructuring (eqs. 22–26).

    Level-1 interiors condensed per substructure, Schur complements assembled
    and condensed level by level, the top solved directly (eq. 25), then back
    substitution (eq. 26). Equal to a direct sparse solve to round-off.

    K_subs: S sparse (n, n) symmetric matrices (e.g. K̄_sub = K_sub + c0 M_sub
    + c1 C_sub) [N/m, …]; F: (n,) or (n, k) [N, N·m]; returns x like F [m, rad].
    To solve many right-hand sides with one factorisation, keep a
    ``MultilevelCondensation(K_subs, tree)`` and call its ``solve``.
    """
    return MultilevelCondensation(K_subs, tree).solve(F)


# --------------------------------------------------------------------------
# Guyan reduction (docs/design.md section 4)
# --------------------------------------------------------------------------

def guyan_reduce_direct(K, M, retained) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Static (Guyan) reduction of the global matrices (docs/design.md section 4).

    T = [I; −K_ss⁻¹K_sb] (rows: all n DOFs; T[retained] = I), K_r = TᵀKT =
    K_bb − K_bs K_ss⁻¹ K_sb, M_r = TᵀMT.

    K, M: (n, n) sparse symmetric [N/m…, kg…]; retained (nr,) distinct DOFs,
    the order of the result. Returns (K_r (nr, nr), M_r (nr, nr), T (n, nr)),
    dense. T is dense n × nr: a reference for moderate sizes; prefer
    ``guyan_reduce_multilevel`` for large models.
    """
    _check_square_symmetric(K, "K")
    _check_square_symmetric(M, "M")
    if M.shape != K.shape:
        raise SubstructuringError(f"M has shape {M.shape}, K has {K.shape}")
    n = K.shape[0]
    b = _index_array(retained, n, "retained")
    s = np.setdiff1d(np.arange(n), b)
    K_r, f = _condense(sp.csr_matrix(K) if sp.issparse(K) else K, b, s, "the condensed DOFs")
    M_r = _mass_condense(sp.csr_matrix(M) if sp.issparse(M) else M, b, s, f.X)
    T = np.zeros((n, b.size))
    T[b, np.arange(b.size)] = 1.0
    T[s] = -f.X
    return K_r, M_r, T


def guyan_reduce_multilevel(K_subs: Sequence, M_subs: Sequence, retained, tree: DecompositionTree,
                            members: Sequence[int] | None = None, level1_extra=None,
                            level1_cache: dict | None = None) -> MultilevelCondensation:
    """Physics-guided Guyan reduction onto ``retained`` (docs/design.md section 4, eqs. 22–24).

    Each level-1 substructure's interior (neither retained nor shared) is
    condensed on its own with M* = T_sᵀ M_s T_s (exact: an interior DOF
    belongs to one substructure only), the results are assembled level by
    level and condensed again. Equal to ``guyan_reduce_direct`` of the summed
    matrices (over ``members``, default all) to round-off.

    K_subs, M_subs: S sparse (n, n) [N/m…, kg…]; retained (nr,) global DOFs.
    Returns a MultilevelCondensation: ``.K``, ``.M`` (nr, nr) in ``retained``
    order, ``.reduce_load(D)`` = TᵀD (nr, m) and ``.expand(x_r)`` = T x_r,
    without forming T.
    """
    return MultilevelCondensation(K_subs, tree, keep=retained, members=members, M_subs=M_subs,
                                  level1_extra=level1_extra, level1_cache=level1_cache)
