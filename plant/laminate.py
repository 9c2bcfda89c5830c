"""Classical lamination theory (CLT) for the reflector's composite plate.

Holds the plane-stress ply stiffness Q, its rotation to the laminate axes
Q̄(θ), and the laminate stiffness matrices A (membrane), B (coupling) and
D (bending) of docs/design.md section 3.  Voigt order (x, y, xy) with engineering
shear strain γxy; all moduli in Pa, lengths in m, so A is N/m, B is N and
D is N·m.

Ply stacking: ``angles_deg`` is listed from the top of the plate (first
entry = outermost ply on the +z side) to the bottom; z is measured from the
laminate mid-plane, so ply k occupies z ∈ [h/2 − (k+1) t, h/2 − k t].
The bending stiffness D = Σ Q̄_k (z_top³ − z_bot³)/3 does not depend on
the direction of listing for a symmetric layup; B does (it is zero for a
symmetric layup, which is why a bending-only plate model is right here).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


class LaminateError(ValueError):
    """Invalid ply properties or stacking sequence."""


def _check_ply(E1: float, E2: float, G12: float, nu12: float) -> None:
    for name, value in (("E1", E1), ("E2", E2), ("G12", G12)):
        if not np.isfinite(value) or value <= 0.0:
            raise LaminateError(f"{name} must be a positive finite modulus in Pa, got {value!r}")
    if not np.isfinite(nu12):
        raise LaminateError(f"nu12 must be finite, got {nu12!r}")
    nu21 = nu12 * E2 / E1
    if nu12 * nu21 >= 1.0:
        raise LaminateError(
            f"ply is not positive definite: nu12*nu21 = {nu12 * nu21:.4g} >= 1 "
            f"(nu12={nu12}, E1={E1}, E2={E2})"
        )


def ply_reduced_stiffness(E1: float, E2: float, G12: float, nu12: float) -> np.ndarray:
    """Plane-stress reduced stiffness Q of an orthotropic ply in its material axes.

    docs/design.md section 3 (CLT).  With ν21 = ν12 E2/E1 and Δ = 1 − ν12 ν21:
    Q11 = E1/Δ, Q22 = E2/Δ, Q12 = ν12 E2/Δ, Q66 = G12, Q16 = Q26 = 0.

    E1, E2, G12 in Pa; nu12 dimensionless.  Returns Q, shape (3, 3), Pa,
    acting on (ε1, ε2, γ12).
    """
    _check_ply(E1, E2, G12, nu12)
    nu21 = nu12 * E2 / E1
    delta = 1.0 - nu12 * nu21
    Q = np.zeros((3, 3))
    Q[0, 0] = E1 / delta
    Q[1, 1] = E2 / delta
    Q[0, 1] = Q[1, 0] = nu12 * E2 / delta
    Q[2, 2] = G12
    return Q


def rotated_ply_stiffness(Q: np.ndarray, angle_deg: float) -> np.ndarray:
    """Transformed reduced stiffness Q̄(θ) of a ply whose fibre axis 1 lies at
    θ (degrees, counter-clockwise from the laminate x axis).

    docs/design.md section 3 (CLT): Q̄ = T⁻¹ Q T⁻ᵀ with the stress transformation
    T(θ) in Voigt form and engineering shear strain (the Reuter factor folded
    in), which gives the textbook expressions, m = cos θ, n = sin θ:
    Q̄11 = Q11 m⁴ + 2(Q12 + 2Q66) m²n² + Q22 n⁴, …,
    Q̄16 = (Q11 − Q12 − 2Q66) m³n + (Q12 − Q22 + 2Q66) m n³.

    Q: (3, 3) Pa, symmetric.  Returns Q̄, shape (3, 3), Pa, acting on
    (εx, εy, γxy).
    """
    Q = np.asarray(Q, dtype=float)
    if Q.shape != (3, 3):
        raise LaminateError(f"Q must have shape (3, 3), got {Q.shape}")
    if not np.all(np.isfinite(Q)):
        raise LaminateError("Q must be finite")
    theta = np.deg2rad(float(angle_deg))
    m, n = np.cos(theta), np.sin(theta)
    # Stress transformation σ_123 = T σ_xyz (tensor shear); strain with
    # engineering shear transforms as ε_123 = T⁻ᵀ ε_xyz, hence
    # σ_xyz = T⁻¹ Q T⁻ᵀ ε_xyz.
    T = np.array(
        [
            [m * m, n * n, 2.0 * m * n],
            [n * n, m * m, -2.0 * m * n],
            [-m * n, m * n, m * m - n * n],
        ]
    )
    Tinv = np.linalg.inv(T)
    # Strain transformation with engineering shear: ε_123 = Tε ε_xyz,
    # Tε = R T R⁻¹ with R = diag(1, 1, 2); Tε = T⁻ᵀ for this T.
    R = np.diag([1.0, 1.0, 2.0])
    T_eps = R @ T @ np.linalg.inv(R)
    Qbar = Tinv @ Q @ T_eps
    return 0.5 * (Qbar + Qbar.T)


@dataclass(frozen=True)
class LaminateStiffness:
    """ABD matrices of a laminate (docs/design.md section 3, CLT).

    A (3, 3) N/m, B (3, 3) N, D (3, 3) N·m; thickness h (m); z (n_plies+1,)
    ply interface coordinates from the top (+h/2) down to the bottom (−h/2), m.
    """

    A: np.ndarray
    B: np.ndarray
    D: np.ndarray
    thickness: float
    z: np.ndarray


def laminate_stiffness(
    angles_deg, ply_thickness, E1: float, E2: float, G12: float, nu12: float
) -> LaminateStiffness:
    """A, B and D matrices of a laminate of identical-material plies.

    docs/design.md section 3 (CLT), z from the mid-plane:
    A = Σ Q̄_k (z_top − z_bot),  B = Σ Q̄_k (z_top² − z_bot²)/2,
    D = Σ Q̄_k (z_top³ − z_bot³)/3.

    angles_deg: (n_plies,) degrees, listed from the top ply down.
    ply_thickness: scalar or (n_plies,) m.  Moduli in Pa.
    """
    angles = np.atleast_1d(np.asarray(angles_deg, dtype=float))
    if angles.ndim != 1 or angles.size == 0:
        raise LaminateError("angles_deg must be a non-empty 1-D sequence of ply angles in degrees")
    if not np.all(np.isfinite(angles)):
        raise LaminateError("ply angles must be finite")
    t = np.asarray(ply_thickness, dtype=float)
    if t.ndim == 0:
        t = np.full(angles.shape, float(t))
    elif t.shape != angles.shape:
        raise LaminateError(
            f"ply_thickness must be a scalar or have one entry per ply ({angles.size}), "
            f"got shape {t.shape}"
        )
    if not np.all(np.isfinite(t)) or np.any(t <= 0.0):
        raise LaminateError("ply thicknesses must be positive and finite (m)")
    Q = ply_reduced_stiffness(E1, E2, G12, nu12)
    h = float(t.sum())
    z = h / 2.0 - np.concatenate(([0.0], np.cumsum(t)))  # top → bottom
    z_top, z_bot = z[:-1], z[1:]
    A = np.zeros((3, 3))
    B = np.zeros((3, 3))
    D = np.zeros((3, 3))
    for angle, zt, zb in zip(angles, z_top, z_bot):
        Qb = rotated_ply_stiffness(Q, angle)
        A += Qb * (zt - zb)
        B += Qb * (zt**2 - zb**2) / 2.0
        D += Qb * (zt**3 - zb**3) / 3.0
    return LaminateStiffness(A=A, B=B, D=D, thickness=h, z=z)


def laminate_bending_stiffness(
    angles_deg, ply_thickness, E1: float, E2: float, G12: float, nu12: float
) -> np.ndarray:
    """Bending stiffness D of a laminate, D = Σ Q̄_k (z_k³ − z_{k−1}³)/3.

    docs/design.md section 3 (CLT), z from the mid-plane, angles listed from the
    top ply (first = outermost).  For the paper's [0/45/-45/90]s, 8 × 0.125 mm,
    E1 = 263 GPa, E2 = 11 GPa, G12 = 5.28 GPa, ν12 = 0.3 this gives
    D11 ≈ 15.30, D22 ≈ 3.44, D12 ≈ 2.37, D66 ≈ 2.53, D16 = D26 ≈ 0.99 N·m.

    angles_deg (n_plies,) degrees; ply_thickness scalar or (n_plies,) m;
    moduli in Pa.  Returns D, shape (3, 3), N·m, acting on the curvatures
    (κx, κy, 2κxy) and giving moments (Mx, My, Mxy) per unit length.
    """
    return laminate_stiffness(angles_deg, ply_thickness, E1, E2, G12, nu12).D


def isotropic_bending_stiffness(E: float, nu: float, h: float) -> np.ndarray:
    """Bending stiffness of a homogeneous isotropic plate (docs/design.md section 3).

    D_iso = E h³ / (12 (1 − ν²)); returns D_iso · [[1, ν, 0], [ν, 1, 0],
    [0, 0, (1 − ν)/2]], shape (3, 3), N·m.  E in Pa, h in m.
    """
    if not (np.isfinite(E) and E > 0.0):
        raise LaminateError(f"E must be positive (Pa), got {E!r}")
    if not (np.isfinite(nu) and -1.0 < nu < 0.5):
        raise LaminateError(f"nu must lie in (-1, 0.5), got {nu!r}")
    if not (np.isfinite(h) and h > 0.0):
        raise LaminateError(f"h must be positive (m), got {h!r}")
    d = E * h**3 / (12.0 * (1.0 - nu**2))
    return d * np.array([[1.0, nu, 0.0], [nu, 1.0, 0.0], [0.0, 0.0, (1.0 - nu) / 2.0]])
