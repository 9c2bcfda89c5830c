"""The plant simulator: the full FE reflector integrated with Newmark-β under a
zero-order-hold, saturated amplifier command, measured by a noisy DIC
(docs/design.md section 3). A plain class with no bus code; the plant process
wraps it.

Model: M ẍ + C ẋ + K x = D u (plant/model.py `ReflectorModel`).
State: x, ẋ, ẍ (n,) over the free DOFs [m, rad and their rates].
Input: amplifier command u (m,) [V], clipped to [u_min, u_max] and held
constant over each sampling period Ts [s] (integrated with `substeps` fixed
Newmark sub-steps of Ts/substeps).
Output (DIC): y = Cobs x + N(0, σ² I) (r,) [m], seeded.

A plant that is not the model (plant/mismatch.py): the model given may be a perturbed one
(`perturbed_model`), the amplifiers may lag (``lag_s``), and a `PlantDisturbance` may set the
initial state, add a thermal load, an impulse and a step of the target.
"""
from __future__ import annotations

import math
import numbers
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

from plant.model import ReflectorModel
from plant.newmark import NewmarkIntegrator, setting_by_name

#: Default Newmark sub-steps per sampling period (Ts = 0.02 s → Δt = 1 ms).
#: Measured on the paper model (2 430 DOFs; benchmarks/bench_plant.py, table 2):
#: over 51 Ts (a 0 → 100 V step, then random commands) the observation-point
#: displacement's max error against a converged reference (paper rule, 400
#: sub-steps, consistent acceleration after each command jump), relative to
#: its peak, is 9.8 % / 5.2 % / 2.6 % / 1.3 % at 5 / 10 / 20 / 40 sub-steps
#: with the dissipative rule. It is first order in Δt for both rules: δ = 0.6
#: is first order, and with δ = ½ the command jump at each Ts (ẍ carried over
#: from before the jump) costs one order too. The static response is exact at
#: any Δt. The cost is linear (≈ 0.3 ms per sub-step at 2 430 DOFs, ≈ 2 ms at
#: 10 620 on an idle core), so 20 sub-steps keep the error near 2.5 % for
#: ≈ 7 ms per Ts (≈ 45 ms on the fine mesh): a 200-step closed loop spends
#: about 1.5 s in the plant.
DEFAULT_SUBSTEPS = 20


class PlantError(ValueError):
    """Invalid plant configuration (model, sampling period, sub-steps, noise)."""


@dataclass(frozen=True, eq=False)
class PlantMeasurement:
    """What the plant reports at sampling step k (docs/design.md sections 3 and 9).

    k: step number; t = k·Ts [s]; y (r,) DIC measurement [m] (true
    displacement plus noise); u (m,) the voltages applied over the interval
    that ended at t [V] (zeros at k = 0); y_true (r,) noise-free observation
    displacement [m]; x, v, a (n,) the full plant state [m, m/s, m/s² and rad
    equivalents], None from a `plant.modal.ModalPlant` that keeps only its modal state.
    Arrays are read-only copies.
    """

    k: int
    t: float
    y: np.ndarray
    u: np.ndarray
    y_true: np.ndarray
    x: np.ndarray
    v: np.ndarray
    a: np.ndarray


@runtime_checkable
class PlantModel(Protocol):
    """What the plant role (plant/node.py `PlantNode`) uses of a plant, and all it uses: the one
    interface a new plant model (a reduced model, a bridge to hardware) implements. Here:
    `Plant` (direct Newmark) and `plant.modal.ModalPlant`; `launcher.system.System.make_plant`
    chooses between them."""

    k: int            # the current step
    ts: float         # the sampling period [s]

    def measure(self) -> PlantMeasurement:
        """The measurement of step k (the same object on every call)."""

    def step(self, command) -> PlantMeasurement:
        """Apply ``command`` (m,) [V] over one period; the measurement of step k + 1."""

    def prepare_period(self) -> None:
        """Real time: precompute the coming period with the held command (may do nothing)."""

    def true_rms(self) -> float:
        """RMS of the true shape error at step k [m] (the run's figure of merit)."""

    def max_abs_residual(self) -> float:
        """Largest |true shape error| at step k [m]."""


class Plant:
    """The simulated reflector (docs/design.md section 3).

    Parameters: ``model`` a ReflectorModel; ``ts`` sampling period [s];
    ``substeps`` Newmark sub-steps per period (int ≥ 1; Δt = ts/substeps;
    default 20, Δt = 1 ms: ≈ 2.5 % transient error for ≈ 7 ms per Ts on the
    paper model, see `DEFAULT_SUBSTEPS` for the measurement);
    ``integrator`` ``"dissipative"`` (default: δ = 0.6, α = 0.3025, damps the
    stiffest modes that the paper's rule leaves ringing after each command
    change) or ``"paper"`` (α = ¼, δ = ½); ``noise_sigma`` DIC noise standard
    deviation [m] (≥ 0); ``seed`` for the noise generator; ``lag_s`` τ [s] of the
    amplifiers' first-order lag (0: the command acts at once; the load of each sub-step
    is D u_a at its end, u_a ← u + (u_a − u)·e^(−Δt/τ)); ``disturbance`` a
    `plant.mismatch.PlantDisturbance` (None: none): initial state, thermal load
    s(t)·K x_T at each sub-step's end, impulse (a velocity jump M⁻¹J at the start of its
    period, ẍ kept in equilibrium), the target's scale from its step on.

    Starts at rest (x = ẋ = ẍ = 0; the disturbance's initial state otherwise, ẍ in
    equilibrium) with u = 0 at k = 0. ``step(command)``
    applies one command over one period; invalid commands (None, wrong
    length, non-numeric, NaN/inf) hold the last valid one and are counted in
    ``rejected_commands``; valid ones are clipped to [u_min, u_max] (counted
    in ``clipped_commands`` when clipping changed them). Same seed and the
    same commands give the same numbers.
    """

    def __init__(
        self,
        model: ReflectorModel,
        ts: float = 0.02,
        substeps: int = DEFAULT_SUBSTEPS,
        integrator: str = "dissipative",
        noise_sigma: float = 1e-5,
        seed: int = 0,
        *,
        lag_s: float = 0.0,
        disturbance=None,
    ):
        if not isinstance(model, ReflectorModel):
            raise PlantError(f"model must be a ReflectorModel, got {type(model).__name__}")
        ts = _as_float("ts", ts)
        if not (math.isfinite(ts) and ts > 0.0):
            raise PlantError(f"sampling period ts must be finite and > 0 s, got {ts!r}")
        if isinstance(substeps, bool) or not isinstance(substeps, numbers.Integral) or substeps < 1:
            raise PlantError(f"substeps must be an integer >= 1, got {substeps!r}")
        noise_sigma = _as_float("noise_sigma", noise_sigma)
        if not (math.isfinite(noise_sigma) and noise_sigma >= 0.0):
            raise PlantError(f"noise_sigma must be finite and >= 0 m, got {noise_sigma!r}")
        if not (model.u_min <= model.u_max):
            raise PlantError(f"model voltage bounds are inverted: [{model.u_min}, {model.u_max}]")
        try:
            self.setting = setting_by_name(integrator)
        except ValueError as exc:
            raise PlantError(str(exc)) from None

        self.model = model
        self.ts = ts
        self.substeps = int(substeps)
        self.dt = ts / self.substeps
        self.integrator_name = integrator
        self.noise_sigma = noise_sigma
        self.seed = seed
        self._rng = np.random.default_rng(seed)
        self._integrator = NewmarkIntegrator(
            model.M, model.C, model.K, self.dt, self.setting.alpha, self.setting.delta
        )
        self._D = np.asarray(model.D, dtype=float)
        self._obs = np.asarray(model.obs_dofs, dtype=np.intp)
        self._target = np.asarray(model.target, dtype=float)
        n, m = model.n_dof, model.n_inputs
        self.k = 0
        self.x = np.zeros(n)
        self.v = np.zeros(n)
        self.a = np.zeros(n)
        self.u = np.zeros(m)  # applied over the interval that ended at t_k
        self._setup_disturbance(lag_s, disturbance)
        self._u_hold = np.zeros(m)  # last valid (clipped) command
        self.rejected_commands = 0
        self.clipped_commands = 0
        self.last_command_status = "none"
        self._prepared = None        # real time: (k, u held, x, v, a) of `prepare_period`
        self._unit_response = None   # (X, V, A) (n, m) each: one period from rest, unit inputs
        self._measurement = self._make_measurement()

    def _setup_disturbance(self, lag_s, disturbance) -> None:
        """The amplifiers' lag and the disturbance's loads, initial state and target."""
        from plant.mismatch import (impulse_velocity, initial_state, lag_factor,
                                    thermal_shape)

        lag_s = _as_float("lag_s", lag_s)
        if not (math.isfinite(lag_s) and lag_s >= 0.0):
            raise PlantError(f"lag_s must be finite and >= 0 s, got {lag_s!r}")
        self.lag_s = lag_s
        self._lag = lag_factor(lag_s, self.dt)
        self._u_act = np.zeros(self.model.n_inputs)     # the amplifiers' output [V]
        self.disturbance = disturbance
        self._nominal_target = self._target
        self._f_thermal = self._dv_impulse = None
        self._time_varying = lag_s > 0.0
        if disturbance is None or disturbance.is_none:
            return
        self._time_varying = True
        if disturbance.thermal_rms_m > 0:
            self._f_thermal = self.model.K @ thermal_shape(self.model, disturbance.thermal_rms_m)
        if disturbance.impulse_step is not None:
            self._dv_impulse = impulse_velocity(self.model, disturbance)
        x0, v0 = initial_state(self.model, disturbance)
        if np.any(x0) or np.any(v0):
            self.x, self.v = x0, v0
            self.a = self._equilibrium_acceleration(np.zeros(self.model.n_dof))
        self._target = self._nominal_target * disturbance.target_scale_at(0)

    def _equilibrium_acceleration(self, f: np.ndarray) -> np.ndarray:
        from plant.newmark import consistent_acceleration

        m = self.model
        return consistent_acceleration(m.M, m.C, m.K, f, self.x, self.v)

    def _load(self, u_act: np.ndarray, t: float) -> np.ndarray:
        """The load (n,) [N] at time t [s] with the amplifiers at u_act (m,) [V]."""
        f = self._D @ u_act
        if self._f_thermal is not None:
            f = f + self.disturbance.thermal_level(t) * self._f_thermal
        return f

    # ------------------------------------------------------------------ state
    @property
    def t(self) -> float:
        """Time of the current step, k·Ts [s]."""
        return self.k * self.ts

    @property
    def n_inputs(self) -> int:
        return self.model.n_inputs

    def measure(self) -> PlantMeasurement:
        """The measurement of the current step k (the same object on every call:
        the noise of step k is drawn once, when the plant reaches k)."""
        return self._measurement

    def true_rms(self) -> float:
        """RMS over the observation points of (y_true − target) at step k [m]."""
        e = self._y_true() - self._target
        return float(np.sqrt(np.mean(e * e)))

    def max_abs_residual(self) -> float:
        """max |y_true − target| over the observation points at step k [m]."""
        return float(np.max(np.abs(self._y_true() - self._target)))

    # ------------------------------------------------------------------ input
    def step(self, command) -> PlantMeasurement:
        """Apply ``command`` (m,) [V] over one sampling period and return the
        measurement of step k + 1 (docs/design.md section 3: saturation, ZOH,
        Newmark sub-steps). An invalid command holds the last valid one."""
        u = self._accept(command)
        prepared, self._prepared = self._prepared, None
        if prepared is not None and prepared[0] == self.k:
            x, v, a = self._superpose(prepared, u)
        else:
            x, v, a = self._integrate(u)
        self.x, self.v, self.a = x, v, a
        self.u = u
        self.k += 1
        if self.disturbance is not None:
            self._target = self._nominal_target * self.disturbance.target_scale_at(self.k)
        self._measurement = self._make_measurement()
        return self._measurement

    def prepare_period(self) -> None:
        """Real time (plant/node.py): integrate the coming period now, before its command
        arrives, with the held command; `step` then only adds the response to the change,
        R Δu with R (3n, m) the period's response to unit inputs from rest (the sub-stepped
        Newmark map is linear in the state and the load: superposition). On the command's
        arrival one (3n × m) product replaces `substeps` sparse solves. Equal to the direct
        integration to rounding (tested to 1e-12 relative), not bit for bit, so the
        deterministic sim clock never calls it. R comes from `unit_response` (computed once)."""
        if self._time_varying:
            return
        u = self._u_hold.copy()
        self._prepared = (self.k, u, *self._integrate(u))

    def _integrate(self, u: np.ndarray):
        """(x, v, a) at t_{k+1} from the current state with u (m,) held over the period."""
        x, v, a = self.x, self.v, self.a
        integrator = self._integrator
        if not self._time_varying:
            f = self._D @ u
            for _ in range(self.substeps):
                x, v, a = integrator.step(x, v, a, f)
            return x, v, a
        dist = self.disturbance
        if dist is not None and dist.impulse_step == self.k and self._dv_impulse is not None:
            v = v + self._dv_impulse
            a = a - _solve_mass(self.model.M, self.model.C @ self._dv_impulse)
        u_act = self._u_act
        for j in range(1, self.substeps + 1):
            u_act = u + (u_act - u) * self._lag
            x, v, a = integrator.step(x, v, a, self._load(u_act, (self.k + j / self.substeps) * self.ts))
        self._u_act = u_act
        return x, v, a

    def _superpose(self, prepared, u: np.ndarray):
        _, u0, x, v, a = prepared
        du = u - u0
        if not np.any(du):
            return x, v, a
        X, V, A = self.unit_response()
        return x + X @ du, v + V @ du, a + A @ du

    def unit_response(self):
        """(X, V, A), each (n, m): the state after one period from rest with input j held at
        1 V in column j (computed once, `substeps` block solves; offline for real time)."""
        if self._unit_response is None:
            n, m = self.model.n_dof, self.model.n_inputs
            X, V, A = np.zeros((n, m)), np.zeros((n, m)), np.zeros((n, m))
            for _ in range(self.substeps):
                X, V, A = self._integrator.step_block(X, V, A, self._D)
            self._unit_response = (X, V, A)
        return self._unit_response

    def _accept(self, command) -> np.ndarray:
        """Validated, clipped command (m,); the held one if ``command`` is invalid."""
        m = self.model.n_inputs
        status = None
        if command is None:
            status = "rejected: missing command"
        else:
            try:
                arr = np.asarray(command, dtype=float)
            except (TypeError, ValueError):
                status = "rejected: not numeric"
            else:
                if arr.shape != (m,):
                    status = f"rejected: shape {arr.shape}, expected ({m},)"
                elif not np.all(np.isfinite(arr)):
                    status = "rejected: non-finite value"
        if status is not None:
            self.rejected_commands += 1
            self.last_command_status = status
            return self._u_hold.copy()
        u = np.clip(arr, self.model.u_min, self.model.u_max)
        if np.any(u != arr):
            self.clipped_commands += 1
            self.last_command_status = "clipped"
        else:
            self.last_command_status = "accepted"
        self._u_hold = u
        return u.copy()

    # ------------------------------------------------------------ measurement
    def _y_true(self) -> np.ndarray:
        """Noise-free displacement at the observation points (r,) at step k [m] (a view)."""
        return self.x[self._obs]

    def _full_state(self) -> tuple:
        """(x, ẋ, ẍ) at step k for the measurement (views; None each when not kept)."""
        return self.x, self.v, self.a

    def _make_measurement(self) -> PlantMeasurement:
        y_true = self._y_true().copy()
        if self.noise_sigma > 0.0:
            y = y_true + self.noise_sigma * self._rng.standard_normal(y_true.size)
        else:
            y = y_true.copy()
        arrays = [y, self.u.copy(), y_true,
                  *(None if s is None else s.copy() for s in self._full_state())]
        for arr in arrays:
            if arr is not None:
                arr.setflags(write=False)
        y, u, y_true, x, v, a = arrays
        return PlantMeasurement(k=self.k, t=self.t, y=y, u=u, y_true=y_true, x=x, v=v, a=a)


def _solve_mass(M, rhs: np.ndarray) -> np.ndarray:
    """M⁻¹ rhs (n,) for the sparse mass matrix (lumped: diagonal, but not assumed)."""
    import scipy.sparse.linalg as spla

    return np.asarray(spla.spsolve(M.tocsc(), rhs), dtype=float)


def _as_float(name: str, value) -> float:
    """value as a float; PlantError naming the parameter otherwise."""
    if isinstance(value, bool):
        raise PlantError(f"{name} must be a number, got {value!r}")
    try:
        return float(value)
    except (TypeError, ValueError):
        raise PlantError(f"{name} must be a number, got {value!r}") from None
