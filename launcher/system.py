"""Offline set-up of a closed-loop run: model, agents' prediction models, MPCs, estimators,
the plant and the coordinator's iteration (docs/design.md sections 3–7).

Pure construction, no bus: `build_system(cfg)` returns a `System` that the in-process runner
and the per-role processes wire to a transport. Work shared between agents whose models
coincide (top-level condensed models with interaction ``all``) is done once.
"""
from __future__ import annotations

import collections
import functools
import hashlib
import inspect
import json
import logging
import os
import shutil
from pathlib import Path
from dataclasses import dataclass, fields, is_dataclass

import numpy as np

from bus_schemas.messages import Limits

from controllers.mpc import LocalMPC, MPCSettings, cost_matrices, cost_weights, extended_block
from controllers.estimator import TruthEstimator
from controllers.node import Observer
from controllers.prediction import prediction_matrices
from controllers.state_slices import SliceLayout
from controllers.reduced_model import (PredictionModelCache, build_centralized_model,
                                       build_prediction_model)
from controllers.substructuring import DecompositionTree
from coordinator.admission import Admission, model_bounds
from coordinator.iteration import (COMBINERS, Combiner, make_combiner, shift_map_for,
                                   shift_moves_for)
from launcher.config import ConfigError, RunConfig, option_names
from plant.modal import MODAL_MAX_DOFS, ModalPlant
from plant.model import ReflectorModel
from plant.newmark import setting_by_name
from plant.scenario import load_scenario
from plant.simulator import Plant, PlantModel



@dataclass
class System:
    """Everything a run needs, built offline."""

    cfg: RunConfig
    model: ReflectorModel
    tree: DecompositionTree
    settings: MPCSettings
    agent_inputs: dict            # {agent id: (m_i,) global actuator indices}
    reduced: dict                 # {agent id: ReducedModel}
    _shared: dict
    cache_dir: str | None = None  # offline matrices shared between processes (CacheEntry)
    _plant_model: ReflectorModel | None = None

    @property
    def agent_ids(self) -> tuple:
        return tuple(sorted(self.agent_inputs))

    def limits(self) -> Limits:
        """Decoding limits of this run's messages."""
        ipa = [len(self.agent_inputs[i]) for i in self.agent_ids]
        n_state = 2 * self.model.n_dof if self.cfg.estimator == "truth" else None
        return Limits(n_obs=self.model.n_obs, n_inputs=self.model.n_inputs,
                      n_agents=len(ipa), inputs_per_agent=tuple(ipa),
                      n_moves=self.settings.n_moves, n_state=n_state)

    def make_mpc(self, agent_id: int) -> LocalMPC:
        """Agent ``agent_id``'s MPC; its offline matrices are shared by identical models in
        this process and, with ``cache_dir``, between processes (`warm_cache`)."""
        return LocalMPC(self.reduced[agent_id], self.settings, len(self.agent_inputs),
                        self._input_subsystem(), cost=self._cost(agent_id))

    def _cost(self, agent_id: int):
        """Agent ``agent_id``'s offline cost matrices (controllers/mpc.py `cost_matrices`):
        from this process's share, the cache, or computed (and stored in the cache)."""
        rm = self.reduced[agent_id]
        key = ("pred", id(rm.M), tuple(rm.input_ids), tuple(rm.obs_rows))
        weights = cost_weights(rm, self.settings, len(self.agent_inputs), self._input_subsystem())
        ckey = key + tuple(hashlib.sha1(w.tobytes()).hexdigest() for w in weights)
        if ckey not in self._shared and self.cache_dir is not None:
            cached = self._load_cached(self._cache_file("mpc", rm, *weights))
            if cached is not None:
                self._shared[ckey] = cached
                OFFLINE_COUNTS["cost_loaded"] += 1
        if ckey not in self._shared:
            OFFLINE_COUNTS["cost_built"] += 1
            if key not in self._shared:
                s = self.settings
                self._shared[key] = prediction_matrices(rm.M, rm.C, rm.K, rm.D, rm.obs_local,
                                                        s.eta, s.points, s.schedule(), s.alpha,
                                                        s.delta)
            self._shared[ckey] = cost_matrices(self._shared[key], *weights)
            if self.cache_dir is not None:
                self._store_cached(self._cache_file("mpc", rm, *weights), self._shared[ckey])
        return self._shared[ckey]

    def make_observer(self, agent_id: int):
        """A fresh estimator of agent ``agent_id`` (its own state; gains shared)."""
        rm = self.reduced[agent_id]
        shift = self._target_shift(rm)
        if self.cfg.estimator == "truth":
            return Observer(TruthEstimator(rm.retained, self.model.n_dof, rm.n_obs),
                            rm.obs_rows, rm.input_ids, shift)
        key = ("kalman", id(rm.M), tuple(rm.input_ids), tuple(rm.obs_rows))
        if key not in self._shared and self.cache_dir is not None:
            cached = self._load_cached(self._cache_file("kalman", rm))
            if cached is not None:
                self._shared[key] = cached
                OFFLINE_COUNTS["kalman_loaded"] += 1
        if key not in self._shared:
            from controllers.estimator import default_kalman

            OFFLINE_COUNTS["kalman_built"] += 1

            # the estimator models the plant's own integrator (plant/newmark.py): its period
            # map is then exact for the reduced model, and the dissipative rule's decaying
            # stiff modes leave the Riccati problem (controllers/estimator.py)
            plant_rule = setting_by_name(self.cfg.plant_integrator)
            self._shared[key] = default_kalman(rm.M, rm.C, rm.K, rm.D, rm.obs_local,
                                               self.settings.ts, self.cfg.plant_substeps,
                                               max(self.cfg.noise, 1e-7),
                                               plant_rule.alpha, plant_rule.delta,
                                               state_noise_ratio=self.cfg.kalman_state,
                                               fast_state_noise_ratio=self.cfg.kalman_fast or None,
                                               switch_nis=self.cfg.kalman_switch,
                                               disturbance_noise_ratio=self.cfg.kalman_disturbance)
            if self.cache_dir is not None:
                self._store_cached(self._cache_file("kalman", rm), self._shared[key])
        return Observer(self._shared[key].fresh(), rm.obs_rows, rm.input_ids, shift)

    def _target_shift(self, rm):
        """Δ(k) (r_i,) of ``--target-step-at``: the target's change at step k on the agent's
        observation points (None without a target step)."""
        dist = self.cfg.plant_disturbance
        if dist.target_step is None:
            return None
        target = np.asarray(rm.target, dtype=float)
        return lambda k: (dist.target_scale_at(k) - 1.0) * target

    def _cache_file(self, kind: str, rm, *extra: np.ndarray) -> "CacheEntry":
        """Entry of ``kind`` ("kalman": the estimator, "mpc": the cost matrices) of ``rm`` in
        the cache, keyed by the SHA-256 of everything it depends on (``extra``: the cost
        weights): every array's dtype, shape and bytes, the settings and the code that
        computes the entries (`code_digest`: a cache that outlives the run never serves
        matrices of other code)."""
        h = hashlib.sha256(code_digest().encode())
        for a in (rm.M, rm.C, rm.K, rm.D, rm.obs_local, rm.obs_rows, rm.input_ids, *extra):
            a = np.ascontiguousarray(a)
            h.update(f"{a.dtype.str}{a.shape}".encode())
            h.update(a.tobytes())
        h.update(repr((kind, self.cfg.plant_integrator, self.cfg.plant_substeps, self.cfg.noise,
                       self.cfg.kalman_disturbance, self.cfg.kalman_state,
                       self.cfg.kalman_fast, self.cfg.kalman_switch,
                       self.settings)).encode())
        return CacheEntry(Path(self.cache_dir), kind, h.hexdigest())

    @staticmethod
    def _load_cached(entry: "CacheEntry"):
        return entry.load()

    @staticmethod
    def _store_cached(entry: "CacheEntry", value) -> None:
        entry.store(value)

    def warm_cache(self) -> None:
        """Compute every agent's estimator and MPC matrices once into ``cache_dir`` (before
        spawning the agents, which then load them: 3.6 s of prediction and cost matrices per
        agent at 24 agents, measured, would otherwise run 24 times side by side), and one
        agent's MPC, whose box-QP kernel numba then compiles once (a machine's first run)
        instead of in every agent at once."""
        for i in self.agent_ids:
            entry = self._model_entry(i)
            if not entry.meta.exists():
                entry.store(self.reduced[i])
            self._cost(i)
            if self.cfg.estimator == "kalman":
                self.make_observer(i)
        self.make_mpc(self.agent_ids[0])

    def cached_for_roles(self) -> bool:
        """Whether every entry a role loads from ``cache_dir`` is there (each agent's
        prediction model, cost matrices and, with the Kalman estimator, its filter): then
        `warm_cache` computes nothing, and the role server may load them at the same time
        (launcher/zenoh_run.py). Only looks for the entries' files."""
        if self.cache_dir is None:
            return False
        for i in self.agent_ids:
            rm = self.reduced[i]
            weights = cost_weights(rm, self.settings, len(self.agent_inputs),
                                   self._input_subsystem())
            entries = [self._model_entry(i), self._cache_file("mpc", rm, *weights)]
            if self.cfg.estimator == "kalman":
                entries.append(self._cache_file("kalman", rm))
            if not all(e.meta.exists() for e in entries):
                return False
        return True

    def _model_entry(self, agent_id: int) -> "CacheEntry":
        """The cache entry of agent ``agent_id``'s prediction model: keyed by the FE model's
        arrays, the agent, its level, exterior and interaction, and the code."""
        h = hashlib.sha256(code_digest().encode())
        h.update(self._model_digest().encode())
        c = self.cfg
        h.update(repr(("reduced", c.controller, int(agent_id), c.level, c.exterior,
                       c.interaction)).encode())
        return CacheEntry(Path(self.cache_dir), "reduced", h.hexdigest())

    def _model_digest(self) -> str:
        """SHA-256 of the FE model's numbers (every array and sparse matrix, the Rayleigh
        coefficients, the tree's levels); computed once."""
        if "model_digest" not in self._shared:
            import scipy.sparse as sp

            h = hashlib.sha256()
            for f in fields(self.model):
                v = getattr(self.model, f.name)
                for part in (v if isinstance(v, tuple) else (v,)):
                    if sp.issparse(part):
                        part = part.tocsr()
                        arrays = (part.data, part.indices, part.indptr)
                        h.update(repr(part.shape).encode())
                    elif isinstance(part, np.ndarray):
                        arrays = (part,)
                    else:
                        h.update(f"{f.name}={part!r};".encode())
                        continue
                    for a in arrays:
                        a = np.ascontiguousarray(a)
                        h.update(f"{f.name}:{a.dtype.str}{a.shape}".encode())
                        h.update(a.tobytes())
            self._shared["model_digest"] = h.hexdigest()
        return self._shared["model_digest"]

    def slice_layout(self) -> SliceLayout | None:
        """The agents' rows of the shared prior (controllers/state_slices.py, docs/design.md
        section 7) where every agent runs the same filter and cost on the same data (the
        shared cost with the Kalman filter, more than one agent), else None."""
        if not (self.cfg.shared_cost and len(self.agent_inputs) > 1
                and self.cfg.estimator == "kalman"):
            return None
        rm, s = self.reduced[self.agent_ids[0]], self.settings
        nz, r, m = 2 * rm.retained.size, rm.obs_rows.size, rm.input_ids.size
        return SliceLayout.even(2 * nz + 2 * r + m * s.n_moves, self.agent_ids)

    def make_combiner(self) -> Combiner:
        """The coordinator's combiner of ``--combine`` (docs/design.md section 6), given the
        run options its rule takes (`rule_options`) and the run's box and warm start."""
        c = self.cfg
        rule = COMBINERS[c.combine_rule]
        return make_combiner(c.combine_rule, self.agent_inputs, self.model.n_inputs,
                             self.settings.n_moves, **rule_options(rule, c),
                             **self.coarse_data(c.combine_rule),
                             u_min=self.model.u_min, u_max=self.model.u_max,
                             shift_moves=shift_moves_for(self.settings),
                             shift_map=shift_map_for(self.settings),
                             plan_steps=int(round(self.settings.horizon / self.settings.ts)))

    def coarse_data(self, rule_name: str) -> dict:
        """What the combination rule ``rule_name`` takes for the coarse level of ``--coarse``:
        {"hessian": the shared G} for ``free-set`` if the rule takes it, else {}."""
        if self.cfg.coarse == "free-set" and "hessian" in _keywords(COMBINERS[rule_name]):
            return {"hessian": self.make_mpc(self.agent_ids[0]).G}
        return {}

    def plant_model(self) -> ReflectorModel:
        """The plant's model (`run_plant_model`); the controllers never see it: their matrices
        come from ``model``."""
        if self._plant_model is None:
            self._plant_model = run_plant_model(self.cfg, self.model)
        return self._plant_model

    def make_admission(self, seed: int | None = None) -> Admission:
        """The coordinator's admission of proposals (coordinator/admission.py): with the shared
        cost of the subspace rule, the bounds of its Hessian G (every agent's model is the
        centralized one) and each agent's extended block; otherwise U_i*'s box only."""
        nm = self.settings.n_moves
        kw = dict(agent_inputs=self.agent_inputs, n_moves=nm, u_min=self.model.u_min,
                  u_max=self.model.u_max, seed=seed)
        if self.cfg.combine_rule != "subspace":
            return Admission(**kw)
        G = self.make_mpc(self.agent_ids[0]).G
        every = np.arange(self.model.n_inputs)
        blocks = {i: extended_block(G, (rows[:, None] * nm + np.arange(nm)).ravel(), every, nm,
                                    self.settings.overlap)
                  for i, rows in self.agent_inputs.items()}
        return Admission(**kw, bounds=model_bounds(G, blocks, self.model.n_inputs))

    def make_plant(self) -> PlantModel:
        """The plant simulator of the run (`make_run_plant` on `plant_model`)."""
        return make_run_plant(self.cfg, self.plant_model())

    def _input_subsystem(self) -> np.ndarray:
        sub = np.zeros(self.model.n_inputs, dtype=int)
        for i, rows in self.agent_inputs.items():
            sub[rows] = i
        return sub


def run_plant_model(cfg: RunConfig, model: ReflectorModel) -> ReflectorModel:
    """The plant's model: ``model`` (on the finer mesh of ``--plant-divisions``,
    `refined_model`) with ``cfg.plant_mismatch`` applied (plant/mismatch.py; ``model`` itself
    when nominal)."""
    from plant.mismatch import perturbed_model, refined_model

    mm = cfg.plant_mismatch
    if mm.divisions is not None:
        model = refined_model(cfg.scenario, model, mm.divisions)
    return perturbed_model(model, mm)


def make_run_plant(cfg: RunConfig, plant_model: ReflectorModel) -> PlantModel:
    """The plant simulator of ``cfg`` on ``plant_model``. ``--clock realtime``: the modal plant
    (plant/modal.py: a period in O(n), the same Newmark numbers to 1e-7 of the peak) when the
    model is small enough for its dense eigenbasis and the plant has no lag or disturbance;
    otherwise, and always in ``--clock sim``, the direct path (with the lag and disturbance)."""
    kw = dict(ts=cfg.ts, substeps=cfg.plant_substeps, integrator=cfg.plant_integrator,
              noise_sigma=cfg.noise, seed=cfg.seed)
    dist = cfg.plant_disturbance
    if cfg.plant_lag == 0 and dist.is_none:
        if cfg.clock == "realtime" and plant_model.n_dof <= MODAL_MAX_DOFS:
            return ModalPlant(plant_model, full_state=cfg.estimator == "truth", **kw)
        return Plant(plant_model, **kw)
    return Plant(plant_model, lag_s=cfg.plant_lag, disturbance=dist, **kw)


log = logging.getLogger(__name__)

#: What this process's offline set-up did, by kind: ``system`` (`build_system` calls), and
#: ``<what>_loaded`` / ``<what>_built`` for the FE model (``model``), the agents' prediction
#: models (``reduced``), cost matrices (``cost``) and estimators (``kalman``). A role reports it
#: in its result file (launcher/roles.py): a role forked from the role server does none of it.
OFFLINE_COUNTS: collections.Counter = collections.Counter()

CACHE_ENV = "REFLECTOR_CACHE_DIR"
#: the packages whose code computes the cached matrices (`code_digest`)
CACHED_CODE = ("controllers", "numerics", "plant")


def default_cache_dir() -> Path:
    """The offline cache that `launch.py run` keeps between runs: ``$REFLECTOR_CACHE_DIR``,
    else ``$XDG_CACHE_HOME/reflector-dmpc/offline``, else ``~/.cache/reflector-dmpc/offline``
    (entries are keyed by everything they depend on, `System._cache_file`)."""
    if os.environ.get(CACHE_ENV, "").strip():
        return Path(os.environ[CACHE_ENV])
    base = os.environ.get("XDG_CACHE_HOME", "").strip() or os.path.join(
        os.path.expanduser("~"), ".cache")
    return Path(base) / "reflector-dmpc" / "offline"


@functools.cache
def code_digest() -> str:
    """SHA-256 of the source of `CACHED_CODE` (every .py file, by name and bytes)."""
    root = Path(__file__).resolve().parent.parent
    h = hashlib.sha256()
    for pkg in CACHED_CODE:
        for f in sorted((root / pkg).glob("*.py")):
            h.update(f"{pkg}/{f.name}\0".encode())
            h.update(f.read_bytes())
    return h.hexdigest()


CACHE_FORMAT = 2      # 1: the arrays in one npz (read into each process's own memory)


def _cacheable_classes() -> dict:
    """The only classes the offline cache rebuilds (by name; nothing else is ever created)."""
    from controllers.estimator import OffsetFreeKalman
    from controllers.mpc import CostMatrices
    from controllers.reduced_model import ReducedModel

    return {"CostMatrices": CostMatrices, "OffsetFreeKalman": OffsetFreeKalman,
            "ReducedModel": ReducedModel}


def _symmetric_psd(name: str, a: np.ndarray, definite: bool) -> str | None:
    """Why ``a`` is not a symmetric positive (semi)definite matrix, or None: square, symmetric
    to 1e-9 of its largest entry, and a Cholesky factor exists (of ``a`` itself when
    ``definite``; of ``a`` + 1e-9·max|a|·I, PSD up to rounding, otherwise)."""
    if a.ndim != 2 or a.shape[0] != a.shape[1]:
        return f"{name} is not square ({a.shape})"
    scale = float(np.max(np.abs(a))) if a.size else 0.0
    if scale == 0.0:
        return f"{name} is zero" if definite else None
    if np.max(np.abs(a - a.T)) > 1e-9 * scale:
        return f"{name} is not symmetric"
    shifted = a if definite else a + 1e-9 * scale * np.eye(a.shape[0])
    try:
        np.linalg.cholesky(shifted)
    except np.linalg.LinAlgError:
        return f"{name} is not positive {'definite' if definite else 'semidefinite'}"
    return None


def _check_cost_matrices(v: dict) -> str | None:
    """What eq. 43 says of the MPC's cost terms: G = WᵀQ̂W + R̂ (R̂ > 0), the QP's Hessian,
    symmetric positive definite; HQH = HᵀQ̂H symmetric with a non-negative diagonal (it enters
    only the cost's constant c(z); a Cholesky factor of it costs as much as the rest of an
    agent's start-up), SQS = diag SᵀQ̂S ≥ 0, yQy = Y_dᵀQ̂Y_d ≥ 0; G (mu, mu), F and c with mu
    rows."""
    G, HQH = v["G"], v["HQH"]
    if G.ndim != 2 or v["F"].shape[:1] != G.shape[:1] or v["c"].shape != G.shape[:1]:
        return "shapes of G, F, c disagree"
    problem = _symmetric_psd("G", G, True)
    if problem:
        return problem
    if HQH.ndim != 2 or HQH.shape[0] != HQH.shape[1] or np.any(np.diag(HQH) < 0) \
            or np.max(np.abs(HQH - HQH.T)) > 1e-9 * max(float(np.max(np.abs(HQH))), 1e-300):
        return "HQH is not symmetric with a non-negative diagonal"
    if np.any(v["SQS"] < 0) or not v["yQy"] >= 0:
        return "a quadratic weight (SQS, yQy) is negative"
    return None


def _check_kalman(v: dict) -> str | None:
    """What the steady-state filter is (controllers/estimator.py): A (n, n), B (n, m),
    Cy (r, n), the prior covariance P symmetric PSD, the error map's spectral radius in [0, 1)
    (a stabilising gain)."""
    n, m, r = v["n_state"], v["n_inputs"], v["n_obs"]
    if v["A"].shape != (n, n) or v["B"].shape != (n, m) or v["Cy"].shape != (r, n):
        return "shapes of A, B, Cy disagree with n_state, n_inputs, n_obs"
    if not 0.0 <= v["spectral_radius"] < 1.0:
        return f"the error map's spectral radius {v['spectral_radius']!r} is not in [0, 1)"
    return _symmetric_psd("prior_cov", v["prior_cov"], False)


def _check_reduced(v: dict) -> str | None:
    """What an agent's prediction model is (controllers/reduced_model.py): M, C, K (nr, nr),
    M and K symmetric, D (nr, m_pred) with one column per predicted input, the observation
    points' positions within the retained DOFs."""
    nr = v["retained"].shape[0]
    if any(v[k].shape != (nr, nr) for k in ("M", "C", "K")) \
            or v["D"].shape != (nr, v["input_ids"].shape[0]):
        return "shapes of M, C, K, D disagree with the retained DOFs and the inputs"
    for k in ("M", "K"):
        a = v[k]
        if np.max(np.abs(a - a.T), initial=0.0) > 1e-9 * max(float(np.max(np.abs(a))), 1e-300):
            return f"{k} is not symmetric"
    if v["obs_local"].size and not (0 <= v["obs_local"].min() and v["obs_local"].max() < nr):
        return "obs_local outside the retained DOFs"
    return None


#: The check of each cacheable class's values (arrays mapped from disk, scalars from json):
#: what the math says of them, beyond being finite (`CacheEntry.load` checks that of all).
_VALUE_CHECKS = {"CostMatrices": _check_cost_matrices, "OffsetFreeKalman": _check_kalman,
                 "ReducedModel": _check_reduced}


def check_cached_values(name: str, values: dict) -> str | None:
    """Why the values of a cached ``name`` object are not usable, or None: every array and
    every number finite, and its class's `_VALUE_CHECKS`."""
    for k, a in values.items():
        if isinstance(a, np.ndarray):
            if a.dtype.kind not in "fiub" or not np.all(np.isfinite(a)):
                return f"{k} holds non-finite or non-numeric values"
        elif isinstance(a, float) and not np.isfinite(a):
            return f"{k} is not finite"
    try:
        return _VALUE_CHECKS[name](values)
    except (KeyError, TypeError, ValueError, AttributeError) as e:
        return f"its values do not fit {name} ({type(e).__name__}: {e})"


def _arrays_digest(arrays: dict) -> str:
    h = hashlib.sha256()
    for name in sorted(arrays):
        a = np.ascontiguousarray(arrays[name])
        h.update(f"{name}:{a.dtype.str}{a.shape}".encode())
        h.update(a.tobytes())
    return h.hexdigest()


@dataclass(frozen=True)
class CacheEntry:
    """One entry of the offline cache: the directory ``<kind>-<key[:20]>/`` with one ``.npy``
    per array and ``<kind>-<key[:20]>.json`` (format, class, the full SHA-256 of the inputs it
    was computed from, the scalars, the SHA-256 of the arrays), written arrays first, json last,
    each atomically. The arrays are mapped read-only (``mmap_mode="r"``, ``allow_pickle=False``):
    the agents of one host whose models coincide (the top level: every agent's matrices are the
    same) then read one physical copy, which the shared cache of the processor holds once
    instead of once per agent (docs/design.md section 5; docs/performance.md).
    Nothing read from disk can run code: the class comes from a fixed list of two, the arrays
    are plain numbers (an object array cannot be mapped). What is loaded is checked as the math
    says it must be (`check_cached_values`: every value finite; the MPC's G symmetric positive
    definite, HQH symmetric; the filter's covariance PSD and its error map stable), since a hash
    recomputed over altered arrays passes the digest. A missing entry is None; a corrupt,
    truncated, foreign, mismatched or implausible one is None with a warning (the caller
    recomputes and rewrites it). A disk that cannot take a new entry (full, read-only) leaves
    nothing of it and raises `launcher.results.ResultsWriteError` naming it."""

    directory: Path
    kind: str
    key: str              # SHA-256 hex digest of the inputs

    @property
    def base(self) -> Path:
        return self.directory / f"{self.kind}-{self.key[:20]}"

    @property
    def arrays_dir(self) -> Path:
        return self.base

    @property
    def meta(self) -> Path:
        return self.base.with_suffix(".json")

    def load(self):
        if not self.meta.exists() and not self.arrays_dir.exists():
            return None
        try:
            meta = json.loads(self.meta.read_text())
            if not isinstance(meta, dict) or meta.get("format") != CACHE_FORMAT:
                raise ValueError("unknown format")
            if meta.get("inputs_sha256") != self.key or meta.get("kind") != self.kind:
                raise ValueError("computed from other inputs")
            cls = _cacheable_classes().get(meta.get("class"))
            if cls is None:
                raise ValueError(f"class {meta.get('class')!r} is not cacheable")
            arrays = {f.stem: np.load(f, mmap_mode="r", allow_pickle=False).view(np.ndarray)
                      for f in sorted(self.arrays_dir.glob("*.npy"))}
            if _arrays_digest(arrays) != meta.get("arrays_sha256"):
                raise ValueError("arrays differ from their recorded hash")
            scalars = meta.get("scalars")
            if not isinstance(scalars, dict) or set(scalars) & set(arrays):
                raise ValueError("bad scalar fields")
            values = {**scalars, **arrays}
            if sorted(values) != sorted(meta.get("fields", ())):
                raise ValueError("fields differ from the recorded ones")
            problem = check_cached_values(cls.__name__, values)
            if problem:
                raise ValueError(problem)
            for name in meta.get("tuples", ()):        # stored as integer arrays
                values[name] = tuple(int(x) for x in values[name])
            obj = cls.__new__(cls)
            if is_dataclass(cls) and sorted(values) != sorted(f.name for f in fields(cls)):
                raise ValueError(f"fields do not match {cls.__name__}")
            for name, value in values.items():
                object.__setattr__(obj, name, value)
            return obj
        except (OSError, ValueError, KeyError, TypeError, EOFError) as e:
            log.warning("offline cache: %s is unusable (%s: %s); recomputing it",
                        self.base.name, type(e).__name__, e)
            return None

    def store(self, value) -> None:
        name = type(value).__name__
        if _cacheable_classes().get(name) is not type(value):
            raise TypeError(f"the offline cache does not store {name}")
        state = ({f.name: getattr(value, f.name) for f in fields(value)} if is_dataclass(value)
                 else dict(vars(value)))
        arrays = {k: v for k, v in state.items() if isinstance(v, np.ndarray)}
        tuples = sorted(k for k, v in state.items() if isinstance(v, tuple)
                        and all(isinstance(x, (int, np.integer)) for x in v))
        arrays.update({k: np.asarray(state[k], dtype=np.int64) for k in tuples})
        scalars = {}
        for k, v in state.items():
            if k in arrays:
                continue
            if isinstance(v, np.generic):
                v = v.item()
            if not isinstance(v, (bool, int, float, str)) and v is not None:
                raise TypeError(f"{name}.{k} ({type(v).__name__}) cannot be cached")
            scalars[k] = v
        from launcher.results import ResultsWriteError, write_text_atomic

        self.directory.mkdir(parents=True, exist_ok=True)
        tag = f".{os.getpid()}.tmp"
        tmp_dir = self.base.with_name(self.base.name + tag)
        shutil.rmtree(tmp_dir, ignore_errors=True)
        try:
            tmp_dir.mkdir()
            for k, a in arrays.items():
                np.save(tmp_dir / f"{k}.npy", a, allow_pickle=False)   # its memory order kept:
            # (a product with a Fortran-order matrix rounds otherwise than with its C-order copy)
        except OSError as e:                  # a full disk: nothing half-written is left
            shutil.rmtree(tmp_dir, ignore_errors=True)
            raise ResultsWriteError.of(self.arrays_dir, e) from None
        shutil.rmtree(self.arrays_dir, ignore_errors=True)   # a damaged entry (mapped files
        try:                                                  # stay valid for their readers)
            os.replace(tmp_dir, self.arrays_dir)
        except OSError:                       # another process stored it meanwhile: keep that
            shutil.rmtree(tmp_dir, ignore_errors=True)
            return
        meta = {"format": CACHE_FORMAT, "kind": self.kind, "class": name,
                "inputs_sha256": self.key, "arrays_sha256": _arrays_digest(arrays),
                "scalars": scalars, "fields": sorted(state), "tuples": tuples}
        write_text_atomic(self.meta, json.dumps(meta, indent=1) + "\n")


class LazyModels(dict):
    """{agent id: ReducedModel}, each built on first use: a role process builds only what it
    needs (the plant and the coordinator none, an agent its own)."""

    def __init__(self, build, ids):
        super().__init__()
        self._build, self.ids = build, tuple(ids)

    def __missing__(self, i):
        if i not in self.ids:
            raise KeyError(i)
        self[i] = model = self._build(i)
        return model


def rule_options(rule: type[Combiner], cfg: RunConfig) -> dict:
    """The run options a combination rule takes, read from its constructor: every keyword
    parameter of its ``__init__`` (and its bases') that is a run option (`--pmax`, `--policy`
    for all; `--tol`, `--stop` for subspace; `--omega`, `--eps` for jacobi). A rule declares its
    options by taking them; nothing here names a rule."""
    names = set(option_names())
    return {name: getattr(cfg, name) for name in sorted(_keywords(rule) & names)}


def _keywords(rule: type[Combiner]) -> set:
    """The keyword-only parameters of a rule's constructor and its bases'."""
    return {p.name for cls in rule.__mro__ if "__init__" in vars(cls)
            for p in inspect.signature(cls.__init__).parameters.values()
            if p.kind is p.KEYWORD_ONLY}


def mpc_settings(cfg: RunConfig, model: ReflectorModel) -> MPCSettings:
    """The agents' MPC settings of a run; the extended block (``--overlap``) only where the
    subspace rule combines (jacobi does not use its direction: no second QP for nothing)."""
    periods = cfg.resolved_block_periods
    return MPCSettings(ts=cfg.ts, horizon=cfg.resolved_horizon, points=cfg.resolved_points,
                       blocks=cfg.resolved_blocks,
                       block_periods=periods, moves=cfg.moves, qu=cfg.qu, qv=cfg.qv, r=cfg.r,
                       cost=cfg.cost, u_min=model.u_min, u_max=model.u_max, solver=cfg.solver,
                       overlap=cfg.overlap if cfg.combine_rule == "subspace" else 0,
                       products=not (cfg.combine_rule == "subspace" and cfg.coarse == "free-set"))


def load_run_model(cfg: RunConfig, cache_dir=None) -> ReflectorModel:
    """The run's model: ``--scenario`` built, or a model directory loaded (launcher/sources.py).
    With ``cache_dir`` a built scenario's model is kept there as a model directory
    (`model_cache_dir`: keyed by the scenario file and the code) and loaded from it the next
    time: its modal analysis alone is most of a build, repeated by every role process
    otherwise; a damaged entry is rebuilt with a warning."""
    from launcher.sources import is_model_dir, load_source_model

    if cache_dir is None or is_model_dir(cfg.scenario):
        return load_source_model(cfg.scenario)
    from plant.model import ModelFormatError, load_model, save_model

    d = model_cache_dir(cfg.scenario, cache_dir)
    if (d / "model.json").is_file():
        try:
            model = load_model(d)
            OFFLINE_COUNTS["model_loaded"] += 1
            return model
        except (ModelFormatError, OSError, ValueError) as e:
            log.warning("offline cache: %s is unusable (%s); rebuilding it", d.name, e)
    model = load_source_model(cfg.scenario)
    OFFLINE_COUNTS["model_built"] += 1
    tmp = d.with_name(f"{d.name}.{os.getpid()}.tmp")
    try:
        shutil.rmtree(tmp, ignore_errors=True)
        save_model(model, tmp)
        shutil.rmtree(d, ignore_errors=True)
        os.replace(tmp, d)
    except OSError:                       # (another process stored it meanwhile: keep that)
        shutil.rmtree(tmp, ignore_errors=True)
    return model


def model_cache_dir(scenario: str, cache_dir) -> Path:
    """The cache's model directory of a scenario: ``model-<SHA-256 of the code
    (`code_digest`) and the scenario file's bytes>``."""
    from launcher.sources import source_path

    h = hashlib.sha256(code_digest().encode())
    h.update(source_path(scenario).read_bytes())
    return Path(cache_dir) / f"model-{h.hexdigest()[:20]}"


def build_system(cfg: RunConfig, model: ReflectorModel | None = None,
                 cache_dir=None, cached_models: bool = False) -> System:
    """Build the run's offline objects for an MPC controller (dmpc or cmpc).
    ``cached_models`` (a role process, with ``cache_dir``): each agent's prediction model is
    loaded from the cache where the launcher stored it (`System.warm_cache`), built if not."""
    OFFLINE_COUNTS["system"] += 1
    model = load_run_model(cfg, cache_dir) if model is None else model
    tree = DecompositionTree.from_model(model)
    settings = mpc_settings(cfg, model)
    cache = PredictionModelCache(model, tree)
    if cfg.controller == "cmpc":
        agent_inputs = {1: np.arange(model.n_inputs)}
        reduced = LazyModels(lambda i: build_centralized_model(model, tree, cache), (1,))
    elif cfg.controller == "dmpc":
        S = model.n_subsystems
        if cfg.agents != S:
            raise ConfigError(f"--agents {cfg.agents}: scenario {cfg.scenario!r} defines "
                              f"{S} subsystems (agents 1..{S})")
        level = cfg.level if cfg.level == "top" else int(cfg.level)
        if level != "top" and level > tree.n_levels:
            raise ConfigError(f"--level {level}: the scenario's tree has levels 1..{tree.n_levels}")
        agent_inputs = {i: np.flatnonzero(model.actuator_subsystem == i) for i in range(1, S + 1)}
        reduced = LazyModels(lambda i: build_prediction_model(model, tree, i, level, cfg.exterior,
                                                              cfg.interaction, cache),
                             tuple(agent_inputs))
    else:
        raise ConfigError(f"controller {cfg.controller!r} has no agents")
    system = System(cfg, model, tree, settings, agent_inputs, reduced, {},
                    None if cache_dir is None else str(cache_dir))
    if cached_models and cache_dir is not None:
        build = reduced._build

        def load_or_build(i):
            loaded = system._model_entry(i).load()
            OFFLINE_COUNTS["reduced_loaded" if loaded else "reduced_built"] += 1
            return loaded or build(i)
        reduced._build = load_or_build
    return system
