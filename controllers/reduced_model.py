"""The agents' prediction models: static condensations of the FE model (docs/design.md section 4).

Agent i's model is the Guyan reduction (eqs. 19–24) of the reflector onto a
retained set of free DOFs, computed the physics-guided way (level-1
substructures condensed on their own, Schur complements assembled level by
level, controllers/substructuring.py):

    M ẍ_r + C ẋ_r + K x_r = D u_pred,   C = γ M + β K,   y_i = x_r[obs_local]

States x_r (nr,) are the retained DOFs' displacements (w [m], θx, θy [rad]);
inputs u_pred (m_pred,) the voltages [V] of the actuators it predicts with
(``input_ids``, 0-based columns of the model's D); outputs y_i (r_i,) the
z-displacements [m] of the observation points it holds (``obs_rows``, indices
into the model's observation list).

Choices (docs/design.md section 4):

- region R: the level-``level`` group of the tree that holds agent i's
  substructure; the model holds R's observation points;
- interaction: ``all`` = every agent's inputs, ``neighbors`` = its own and its
  level-1 neighbours', ``none`` = its own; inputs left out are not predicted;
- retained set: R's observation DOFs plus every free DOF of the end nodes of
  the predicted actuators (ascending DOF order);
- exterior ``condensed`` (default): the whole structure is condensed onto that
  set and each predicted actuator's load is condensed too (TᵀD, eq. 22's F*
  per volt): statically exact for every predicted input;
- exterior ``free``: only R's elements (Σ K_sub, M_sub over R), R's interface
  to the rest left free (condensed like interior DOFs), the decoupled
  subsystem of eq. 12. An actuator of a predicted agent whose end-node DOFs or
  load lie (partly) outside R's DOFs cannot be represented by R's elements: it
  is dropped from ``input_ids`` (and an agent left with none of its own
  actuators is an error). ``predicted_agents`` then lists only agents that
  keep at least one input.

``PredictionModelCache`` shares work between agents of one model: per region
one multilevel reduction onto all its candidate DOFs (observation and
actuator-node DOFs), from which each agent's retained set is condensed once
more (exact: Guyan reductions compose), and the final models by (region,
retained set) — at the top level with interaction ``all`` every agent, and the
centralized model, use the very same arrays.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from controllers.substructuring import (
    DecompositionTree,
    MultilevelCondensation,
    SubstructuringError,
    check_symmetric,
    condense_load,
    condense_mass,
    schur_complement,
)

__all__ = [
    "ReducedModelError",
    "ReducedModel",
    "PredictionModelCache",
    "build_prediction_model",
    "build_prediction_models",
    "build_centralized_model",
    "EXTERIOR_MODES",
    "INTERACTION_MODES",
]

EXTERIOR_MODES = ("condensed", "free")
INTERACTION_MODES = ("all", "neighbors", "none")


class ReducedModelError(ValueError):
    """A prediction model cannot be built as asked (bad mode, id, or model)."""


def _frozen(a, dtype=None) -> np.ndarray:
    a = np.array(a, dtype=dtype)
    a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False)
class ReducedModel:
    """Agent ``agent_id``'s prediction model (docs/design.md section 4).

    M, C, K: (nr, nr) dense reduced mass [kg…], damping, stiffness [N/m…],
    C = γM + βK; D: (nr, m_pred) load per volt of the predicted inputs
    [N/V, N·m/V]; retained (nr,) free-DOF indices of the states; input_ids
    (m_pred,) 0-based model actuator indices (columns of the model's D) of the
    predicted inputs, ascending; own_inputs (m_i,) positions in input_ids of
    this agent's actuators; predicted_agents: ids whose inputs it predicts;
    obs_rows (r_i,) indices into the model's observation list; obs_local
    (r_i,) positions of their DOFs in ``retained``; obs_subsystem (r_i,);
    target (r_i,) desired z [m]; agent_id; level (1..L, resolved); exterior;
    interaction. Arrays are read-only (they may be shared between agents).
    """

    M: np.ndarray
    C: np.ndarray
    K: np.ndarray
    D: np.ndarray
    retained: np.ndarray
    input_ids: np.ndarray
    own_inputs: np.ndarray
    predicted_agents: tuple
    obs_rows: np.ndarray
    obs_local: np.ndarray
    obs_subsystem: np.ndarray
    target: np.ndarray
    agent_id: int
    level: int
    exterior: str
    interaction: str

    @property
    def n_retained(self) -> int:
        return int(self.retained.size)

    @property
    def n_inputs(self) -> int:
        """m_pred, the number of predicted inputs."""
        return int(self.input_ids.size)

    @property
    def n_obs(self) -> int:
        return int(self.obs_rows.size)

    @property
    def own_input_ids(self) -> np.ndarray:
        """(m_i,) model actuator indices of this agent's own inputs."""
        return self.input_ids[self.own_inputs]

    @property
    def Cobs(self) -> np.ndarray:
        """(r_i, nr) dense output map: y_i = Cobs x_r."""
        out = np.zeros((self.obs_local.size, self.retained.size))
        out[np.arange(self.obs_local.size), self.obs_local] = 1.0
        return out

    def static_response(self) -> np.ndarray:
        """(r_i, m_pred) static displacement at the observation points per volt [m/V]: (K⁻¹D)[obs_local]."""
        return np.linalg.solve(self.K, self.D)[self.obs_local]


def _validate_model(model, tree: DecompositionTree) -> None:
    n, S = model.n_dof, model.n_subsystems
    if tree.n_dof != n:
        raise ReducedModelError(f"tree has {tree.n_dof} DOFs, model has {n}")
    if tree.n_substructures != S:
        raise ReducedModelError(f"tree has {tree.n_substructures} substructures, model has {S}")
    D = np.asarray(model.D)
    if D.ndim != 2 or D.shape[0] != n:
        raise ReducedModelError(f"model D must be ({n}, m), got {D.shape}")
    m = D.shape[1]
    if np.shape(model.actuator_nodes) != (m, 2):
        raise ReducedModelError(f"actuator_nodes must be ({m}, 2), got {np.shape(model.actuator_nodes)}")
    asub = np.asarray(model.actuator_subsystem)
    if asub.shape != (m,) or (m and (asub.min() < 1 or asub.max() > S)):
        raise ReducedModelError(f"actuator_subsystem must be ({m},) ids in 1..{S}")
    r = np.size(model.obs_dofs)
    od = np.asarray(model.obs_dofs)
    if r and (od.min() < 0 or od.max() >= n):
        raise ReducedModelError(f"obs_dofs outside 0..{n - 1}")
    osub = np.asarray(model.obs_subsystem)
    if osub.shape != (r,) or (r and (osub.min() < 1 or osub.max() > S)):
        raise ReducedModelError(f"obs_subsystem must be ({r},) ids in 1..{S}")
    if np.shape(model.target) != (r,):
        raise ReducedModelError(f"target must be ({r},), got {np.shape(model.target)}")
    if np.shape(model.dof_nodes) != (n,):
        raise ReducedModelError(f"dof_nodes must be ({n},), got {np.shape(model.dof_nodes)}")


class PredictionModelCache:
    """Work shared between the prediction models of one (model, tree) pair.

    For each region (tuple of included substructures) it holds one multilevel
    reduction onto the region's *candidate* DOFs — every observation DOF and
    every free DOF of every actuator end node lying in the region — and the
    condensed load TᵀD of all actuators; an agent's retained set (a subset of
    those) is then condensed out of it once more (eq. 22 on the top level's
    dense matrices; exact, Guyan reductions compose). The final models are
    cached by (region, retained set), so agents with equal models share one.
    Build it once per process and pass it to ``build_prediction_model``.
    """

    def __init__(self, model, tree: DecompositionTree | None = None):
        tree = DecompositionTree.from_model(model) if tree is None else tree
        _validate_model(model, tree)
        try:
            for s in range(1, tree.n_substructures + 1):
                check_symmetric(model.K_sub[s - 1], f"K_sub[{s}]")
                check_symmetric(model.M_sub[s - 1], f"M_sub[{s}]")
        except SubstructuringError as exc:
            raise ReducedModelError(str(exc)) from exc
        self.model = model
        self.tree = tree
        dof_nodes = np.asarray(model.dof_nodes)
        order = np.argsort(dof_nodes, kind="stable")
        sorted_nodes = dof_nodes[order]

        def node_dofs(nodes) -> np.ndarray:
            lo = np.searchsorted(sorted_nodes, nodes, side="left")
            hi = np.searchsorted(sorted_nodes, nodes, side="right")
            return np.unique(np.concatenate([order[a:b] for a, b in zip(lo, hi)])).astype(np.int64)

        D = np.asarray(model.D, dtype=float)
        self.actuator_dofs = tuple(node_dofs(np.asarray(e)) for e in model.actuator_nodes)
        self.load_support = tuple(np.flatnonzero(D[:, j]) for j in range(D.shape[1]))
        parts = [np.asarray(model.obs_dofs, dtype=np.int64)] + list(self.actuator_dofs)
        self.candidates = np.unique(np.concatenate(parts)).astype(np.int64)
        self._level1: dict = {}
        self._regions: dict = {}
        self._models: dict = {}

    def region_reduction(self, members: tuple) -> tuple[MultilevelCondensation, np.ndarray]:
        """Multilevel reduction of substructures ``members`` onto their candidate DOFs, and its TᵀD (nc, m)."""
        hit = self._regions.get(members)
        if hit is None:
            m, tree = self.model, self.tree
            mask = np.zeros(tree.n_dof, dtype=bool)
            for s in members:
                mask[tree.dofs(s)] = True
            keep = self.candidates[mask[self.candidates]]
            red = MultilevelCondensation(m.K_sub, tree, keep=keep, members=members, M_subs=m.M_sub,
                                         level1_cache=self._level1, check_symmetry=False)
            Dc = red.reduce_load(np.asarray(m.D, dtype=float))
            hit = (red, Dc)
            self._regions[members] = hit
        return hit

    def reduction(self, members: tuple, retained: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(K_r, M_r, D_r) of substructures ``members`` condensed onto ``retained`` (ascending candidate DOFs).

        K_r, M_r (nr, nr), D_r = TᵀD (nr, m) for every model actuator (rows of
        D outside ``members`` ignored); read-only, cached.
        """
        key = (members, retained.tobytes())
        hit = self._models.get(key)
        if hit is None:
            red, Dc = self.region_reduction(members)
            p = np.searchsorted(red.keep, retained)
            if np.any(p >= red.keep.size) or np.any(red.keep[np.minimum(p, red.keep.size - 1)] != retained):
                raise ReducedModelError("retained DOFs must be observation or actuator-node DOFs of the region")
            q = np.setdiff1d(np.arange(red.keep.size), p)
            if q.size == 0:
                K, M, Dr = red.K, red.M, Dc
            else:
                K, f = schur_complement(red.K, p, q)
                M = condense_mass(red.M, f)
                Dr = condense_load(red.K, Dc, p, q, f)
            hit = tuple(_frozen(a) for a in (K, M, Dr))
            self._models[key] = hit
        return hit


def _check_mode(value: str, allowed: Sequence[str], name: str) -> str:
    if not isinstance(value, str) or value not in allowed:
        raise ReducedModelError(f"{name} must be one of {', '.join(allowed)}; got {value!r}")
    return value


def _assemble(cache: PredictionModelCache, members: tuple, obs_rows: np.ndarray, input_ids: np.ndarray,
              own_mask: np.ndarray, agent_id: int, level: int, exterior: str, interaction: str,
              obs_subsystem: np.ndarray | None = None, predicted: tuple | None = None) -> ReducedModel:
    model = cache.model
    obs_dofs = np.asarray(model.obs_dofs, dtype=np.int64)[obs_rows]
    parts = [obs_dofs] + [cache.actuator_dofs[j] for j in input_ids]
    retained = np.unique(np.concatenate(parts)).astype(np.int64)
    retained.setflags(write=False)
    try:
        K, M, D_all = cache.reduction(members, retained)
    except SubstructuringError as exc:
        raise ReducedModelError(f"agent {agent_id}: cannot condense substructures {members}: {exc}") from exc
    Dr = D_all[:, input_ids]
    C = model.rayleigh_gamma * M + model.rayleigh_beta * K
    if predicted is None:
        predicted = tuple(sorted(set(int(a) for a in np.asarray(model.actuator_subsystem)[input_ids])))
    osub = np.asarray(model.obs_subsystem)[obs_rows] if obs_subsystem is None else obs_subsystem
    return ReducedModel(
        M=M, C=_frozen(C), K=K, D=_frozen(Dr), retained=retained,
        input_ids=_frozen(input_ids, np.int64), own_inputs=_frozen(np.flatnonzero(own_mask), np.int64),
        predicted_agents=predicted, obs_rows=_frozen(obs_rows, np.int64),
        obs_local=_frozen(np.searchsorted(retained, obs_dofs), np.int64),
        obs_subsystem=_frozen(osub, np.int64), target=_frozen(np.asarray(model.target, dtype=float)[obs_rows]),
        agent_id=int(agent_id), level=int(level), exterior=exterior, interaction=interaction)


def build_prediction_model(model, tree: DecompositionTree, agent_id: int, level="top", exterior: str = "condensed",
                           interaction: str = "all", cache: PredictionModelCache | None = None) -> ReducedModel:
    """Agent ``agent_id``'s prediction model (docs/design.md section 4; eqs. 2–4, 12, 19–24).

    model: ReflectorModel; tree: its DecompositionTree; agent_id 1..S; level
    1..L or "top" (region R = the level's group holding agent_id); exterior
    "condensed" | "free"; interaction "all" | "neighbors" | "none"; cache: a
    PredictionModelCache of this (model, tree) to share work between agents.
    See the module docstring for the retained set and the modes.
    """
    exterior = _check_mode(exterior, EXTERIOR_MODES, "exterior")
    interaction = _check_mode(interaction, INTERACTION_MODES, "interaction")
    if cache is None:
        cache = PredictionModelCache(model, tree)
    elif cache.model is not model or cache.tree is not tree:
        raise ReducedModelError("the cache was built for another model or tree")
    try:
        lv = tree.resolve_level(level)
        R = tree.region(agent_id, lv)
        neighbors = tree.neighbors(agent_id)
    except SubstructuringError as exc:
        raise ReducedModelError(str(exc)) from exc
    S = tree.n_substructures
    if interaction == "all":
        predicted = tuple(range(1, S + 1))
    elif interaction == "neighbors":
        predicted = tuple(sorted((agent_id,) + neighbors))
    else:
        predicted = (agent_id,)
    asub = np.asarray(model.actuator_subsystem)
    obs_rows = np.flatnonzero(np.isin(np.asarray(model.obs_subsystem), R))
    input_ids = np.flatnonzero(np.isin(asub, predicted))
    if exterior == "free":
        members = R
        region_mask = np.zeros(tree.n_dof, dtype=bool)
        for s in R:
            region_mask[tree.dofs(s)] = True
        keep = [j for j in input_ids
                if region_mask[cache.actuator_dofs[j]].all() and region_mask[cache.load_support[j]].all()]
        input_ids = np.asarray(keep, dtype=np.int64)
    else:
        members = tuple(range(1, S + 1))
    own_mask = asub[input_ids] == agent_id
    if not own_mask.any():
        raise ReducedModelError(
            f"agent {agent_id} has no actuator its model can represent (exterior {exterior}, region {R})")
    return _assemble(cache, members, obs_rows, input_ids, own_mask, agent_id, lv, exterior, interaction)


def build_prediction_models(model, tree: DecompositionTree, level="top", exterior: str = "condensed",
                            interaction: str = "all", agent_ids: Sequence[int] | None = None,
                            cache: PredictionModelCache | None = None) -> dict:
    """Prediction models of several agents (default 1..S) with one shared cache: {agent_id: ReducedModel}."""
    cache = PredictionModelCache(model, tree) if cache is None else cache
    ids = range(1, tree.n_substructures + 1) if agent_ids is None else agent_ids
    return {int(i): build_prediction_model(model, tree, int(i), level, exterior, interaction, cache) for i in ids}


def build_centralized_model(model, tree: DecompositionTree, cache: PredictionModelCache | None = None) -> ReducedModel:
    """The centralized (CMPC) model: one agent, S = 1 view (docs/design.md sections 4, 8).

    The whole structure condensed onto every observation DOF and every
    actuator-node DOF, all inputs predicted and owned, all observation points
    held; agent_id 1, predicted_agents (1,), obs_subsystem all 1, level = the
    top level L. Equal to every agent's top-level condensed model with
    interaction "all" (except agent_id, own_inputs, predicted_agents,
    obs_subsystem).
    """
    if cache is None:
        cache = PredictionModelCache(model, tree)
    elif cache.model is not model or cache.tree is not tree:
        raise ReducedModelError("the cache was built for another model or tree")
    m, r = model.n_inputs, model.n_obs
    if m == 0:
        raise ReducedModelError("the model has no actuators")
    return _assemble(cache, tuple(range(1, tree.n_substructures + 1)), np.arange(r), np.arange(m),
                     np.ones(m, dtype=bool), 1, tree.n_levels, "condensed", "all",
                     obs_subsystem=np.ones(r, dtype=np.int64), predicted=(1,))
