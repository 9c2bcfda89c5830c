"""The Newmark-β integration constants c0..c7 (docs/design.md section 3, paper eqs. 13–18):
one definition for the plant's integrator (`plant.newmark`) and the controllers' prediction
(`controllers.prediction`)."""
from __future__ import annotations

#: The names of `newmark_coefficients`' values, in order.
COEFFICIENTS = ("c0", "c1", "c2", "c3", "c4", "c5", "c6", "c7")


def newmark_coefficients(dt: float, alpha: float, delta: float) -> tuple[float, ...]:
    """c0..c7 for step Δt = ``dt`` [s] and parameters α, δ:

    c0 = 1/(α Δt²) [1/s²], c1 = δ/(α Δt) [1/s], c2 = 1/(α Δt) [1/s],
    c3 = 1/(2α) − 1 [-], c4 = δ/α − 1 [-], c5 = (Δt/2)(δ/α − 2) [s],
    c6 = Δt (1 − δ) [s], c7 = δ Δt [s].
    """
    c0 = 1.0 / (alpha * dt * dt)
    c1 = delta / (alpha * dt)
    c2 = 1.0 / (alpha * dt)
    c3 = 1.0 / (2.0 * alpha) - 1.0
    c4 = delta / alpha - 1.0
    c5 = 0.5 * dt * (delta / alpha - 2.0)
    c6 = dt * (1.0 - delta)
    c7 = delta * dt
    return c0, c1, c2, c3, c4, c5, c6, c7
