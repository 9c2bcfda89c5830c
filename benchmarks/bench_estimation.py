"""Benchmark of the prediction matrices and the offset-free Kalman filter
(docs/design.md sections 5 and 7) on the paper scenario's centralized (top-level,
condensed) reduced model.

Times, best of ``--repeat`` runs (wall clock, seconds):
  prediction   prediction_matrices, T = 0.16 s, N = 10, Nu = ``--blocks``
  kalman       default_kalman (period model, Schur truncation, DARE) with the
               plant's integrator (``--integrator``, ``--substeps``)
and then runs the filter for ``--steps`` sampling periods against the plant
simulator (full FE model, DIC noise σ, 70 V on all actuators for half the run,
then random commands every 20 steps) and reports the RMS error of the
estimated observation displacements Cy ẑ + d̂ against the true ones.

    OPENBLAS_NUM_THREADS=1 python benchmarks/bench_estimation.py [--integrator dissipative|paper]
        [--substeps 10] [--threshold 0.05] [--blocks 1] [--steps 200] [--repeat 1]
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from benchmarks.bench_model import best_of  # noqa: E402
from controllers.estimator import default_kalman  # noqa: E402
from controllers.prediction import input_schedule, prediction_matrices  # noqa: E402
from controllers.reduced_model import PredictionModelCache, build_centralized_model  # noqa: E402
from controllers.substructuring import DecompositionTree  # noqa: E402
from plant.model import build_model  # noqa: E402
from plant.newmark import SETTINGS, setting_by_name  # noqa: E402
from plant.scenario import load_scenario  # noqa: E402
from plant.simulator import Plant  # noqa: E402


def main(integrator: str, substeps: int, threshold: float, blocks: int, steps: int, repeat: int,
         sigma: float) -> None:
    model = build_model(load_scenario("paper"))
    tree = DecompositionTree.from_model(model)
    rm = build_centralized_model(model, tree, PredictionModelCache(model, tree))
    print(f"model: {model.n_dof} DOFs; reduced nr = {rm.n_retained}, r = {rm.n_obs}, m = {rm.n_inputs}")
    E = input_schedule(10, 0.016, 0.02, blocks)
    t, pred = best_of(lambda: prediction_matrices(rm.M, rm.C, rm.K, rm.D, rm.obs_local, 0.016, 10, E),
                      repeat)
    print(f"prediction  {t:7.3f} s  H {pred.H.shape}, W {pred.W.shape}")
    alpha, delta = setting_by_name(integrator)
    t, kf = best_of(lambda: default_kalman(rm.M, rm.C, rm.K, rm.D, rm.obs_local, 0.02, substeps, sigma,
                                           alpha, delta, modal_threshold=threshold), repeat)
    print(f"kalman      {t:7.3f} s  ({integrator}, {substeps} substeps, threshold {threshold}): "
          f"retained {kf.n_retained} of {kf.n_state} modes + {kf.n_obs} disturbances, "
          f"spectral radius {kf.spectral_radius:.6f}, DARE residual {kf.dare_residual:.1e}")
    plant = Plant(model, ts=0.02, substeps=substeps, integrator=integrator, noise_sigma=sigma, seed=1)
    rng = np.random.default_rng(0)
    kf.update(plant.measure().y[rm.obs_rows])
    u = np.full(model.n_inputs, 70.0)
    err = []
    for k in range(1, steps + 1):
        if k > steps // 2 and k % 20 == 0:
            u = rng.uniform(0.0, 150.0, model.n_inputs)
        meas = plant.step(u)
        kf.predict(meas.u[rm.input_ids])
        est = kf.update(meas.y[rm.obs_rows])
        y_hat = est.z[rm.obs_local] + est.d
        err.append(np.sqrt(np.mean((y_hat - meas.y_true[rm.obs_rows]) ** 2)))
    err = np.array(err)
    q = max(1, steps // 4)
    print(f"estimate    RMS(Cy ẑ + d̂ − y_true): first {q} steps {err[:q].mean():.2e} m, "
          f"last {q} steps {err[-q:].mean():.2e} m (σ = {sigma:.0e} m, "
          f"true RMS displacement {np.sqrt(np.mean(meas.y_true ** 2)):.2e} m)")


if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--integrator", choices=tuple(SETTINGS), default="dissipative")
    p.add_argument("--substeps", type=int, default=10)
    p.add_argument("--threshold", type=float, default=0.05)
    p.add_argument("--blocks", type=int, default=1)
    p.add_argument("--steps", type=int, default=200)
    p.add_argument("--repeat", type=int, default=1)
    p.add_argument("--sigma", type=float, default=1e-5)
    a = p.parse_args()
    main(a.integrator, a.substeps, a.threshold, a.blocks, a.steps, a.repeat, a.sigma)
