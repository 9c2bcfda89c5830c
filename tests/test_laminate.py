"""Classical lamination theory (plant/laminate.py) against the docs/design.md
section 3 check value, hand-computed single plies and the isotropic plate."""
from __future__ import annotations

import numpy as np
import pytest

from plant.laminate import (
    LaminateError,
    isotropic_bending_stiffness,
    laminate_bending_stiffness,
    laminate_stiffness,
    ply_reduced_stiffness,
    rotated_ply_stiffness,
)

# docs/design.md section 3 material (T300-class CFRP) and layup.
E1, E2, G12, NU12 = 263e9, 11e9, 5.28e9, 0.3
LAYUP = [0, 45, -45, 90, 90, -45, 45, 0]  # [0/45/-45/90]s
T_PLY = 0.125e-3


def test_paper_layup_matches_design_check_value():
    D = laminate_bending_stiffness(LAYUP, T_PLY, E1, E2, G12, NU12)
    # Rounded figures from docs/design.md section 3.
    expected = np.array([[15.30, 2.37, 0.99], [2.37, 3.44, 0.99], [0.99, 0.99, 2.53]])
    np.testing.assert_allclose(D, expected, rtol=1e-2)
    assert D.shape == (3, 3)
    np.testing.assert_allclose(D, D.T, rtol=0, atol=1e-14)
    # ±45 plies at equal |z| distance would cancel; here they do not, and the
    # two coupling terms come out equal for this layup.
    np.testing.assert_allclose(D[0, 2], D[1, 2], rtol=1e-12)
    assert np.all(np.linalg.eigvalsh(D) > 0.0)


def test_symmetric_layup_has_no_coupling_and_A_is_thickness_weighted():
    lam = laminate_stiffness(LAYUP, T_PLY, E1, E2, G12, NU12)
    np.testing.assert_allclose(lam.B, 0.0, atol=1e-9 * np.abs(lam.A).max() * T_PLY)
    assert lam.thickness == pytest.approx(8 * T_PLY, rel=1e-15)
    np.testing.assert_allclose(lam.z[[0, -1]], [4 * T_PLY, -4 * T_PLY], rtol=1e-15)
    Q = ply_reduced_stiffness(E1, E2, G12, NU12)
    A_hand = 2 * T_PLY * sum(rotated_ply_stiffness(Q, a) for a in (0, 45, -45, 90))
    np.testing.assert_allclose(lam.A, A_hand, rtol=1e-12, atol=1e-12 * A_hand[0, 0])


def test_unsymmetric_layup_has_coupling():
    lam = laminate_stiffness([0, 90], T_PLY, E1, E2, G12, NU12)
    # Cross-ply [0/90]: B11 = −B22 = (Q11 − Q22) t²/2 with the 0° ply on top.
    Q = ply_reduced_stiffness(E1, E2, G12, NU12)
    b = (Q[0, 0] - Q[1, 1]) * T_PLY**2 / 2.0
    np.testing.assert_allclose(np.diag(lam.B), [b, -b, 0.0], rtol=1e-12, atol=1e-12 * b)


def test_single_ply_hand_computed():
    h = 1.0e-3
    D = laminate_bending_stiffness([0], h, E1, E2, G12, NU12)
    nu21 = NU12 * E2 / E1  # 0.012547...
    delta = 1.0 - NU12 * nu21
    factor = h**3 / 12.0
    np.testing.assert_allclose(D[0, 0], E1 / delta * factor, rtol=1e-14)
    np.testing.assert_allclose(D[1, 1], E2 / delta * factor, rtol=1e-14)
    np.testing.assert_allclose(D[0, 1], NU12 * E2 / delta * factor, rtol=1e-14)
    np.testing.assert_allclose(D[2, 2], G12 * factor, rtol=1e-14)
    np.testing.assert_allclose(D[[0, 1], [2, 2]], 0.0, atol=1e-15)
    # Numbers by hand: 263e9 / (1 − 0.3·0.3·11/263) · 1e-9/12 = 21.9995 N·m.
    assert D[0, 0] == pytest.approx(21.9995, abs=1e-4)
    # A 90° ply swaps the 1 and 2 directions.
    D90 = laminate_bending_stiffness([90], h, E1, E2, G12, NU12)
    np.testing.assert_allclose(D90[0, 0], D[1, 1], rtol=1e-12)
    np.testing.assert_allclose(D90[1, 1], D[0, 0], rtol=1e-12)
    # Splitting the ply into four of the same angle changes nothing.
    D4 = laminate_bending_stiffness([0, 0, 0, 0], h / 4, E1, E2, G12, NU12)
    np.testing.assert_allclose(D4, D, rtol=1e-12)


def test_isotropic_laminate_equals_plate_formula_at_any_angle():
    E, nu, h = 70e9, 0.33, 2e-3
    G = E / (2 * (1 + nu))
    D_formula = isotropic_bending_stiffness(E, nu, h)
    assert D_formula[0, 0] == pytest.approx(E * h**3 / (12 * (1 - nu**2)), rel=1e-14)
    for angles in ([0], [30, -60, 17], [45, 45]):
        D = laminate_bending_stiffness(angles, h / len(angles), E, E, G, nu)
        np.testing.assert_allclose(D, D_formula, rtol=1e-12, atol=1e-12 * D_formula[0, 0])


def test_rotation_properties():
    Q = ply_reduced_stiffness(E1, E2, G12, NU12)
    np.testing.assert_allclose(rotated_ply_stiffness(Q, 0.0), Q, rtol=1e-14, atol=1e-3)
    np.testing.assert_allclose(
        rotated_ply_stiffness(Q, 180.0), Q, rtol=1e-12, atol=1e-6 * Q[0, 0]
    )
    # Rotations compose: Q̄(30)(25) = Q̄(55).
    np.testing.assert_allclose(
        rotated_ply_stiffness(rotated_ply_stiffness(Q, 30.0), 25.0),
        rotated_ply_stiffness(Q, 55.0),
        rtol=1e-12,
        atol=1e-9 * Q[0, 0],
    )
    # Textbook Q̄16 at 45°: (Q11 − Q22)/4.
    Qb = rotated_ply_stiffness(Q, 45.0)
    assert Qb[0, 2] == pytest.approx((Q[0, 0] - Q[1, 1]) / 4.0, rel=1e-12)
    # ±θ plies have opposite shear-extension coupling.
    np.testing.assert_allclose(
        rotated_ply_stiffness(Q, -45.0)[0, 2], -Qb[0, 2], rtol=1e-12
    )


@pytest.mark.parametrize(
    "args",
    [
        dict(angles_deg=[], ply_thickness=T_PLY),
        dict(angles_deg=[0, 90], ply_thickness=-1e-3),
        dict(angles_deg=[0, 90], ply_thickness=[1e-3, 1e-3, 1e-3]),
        dict(angles_deg=[0, np.nan], ply_thickness=T_PLY),
    ],
)
def test_invalid_layup_raises(args):
    with pytest.raises(LaminateError):
        laminate_bending_stiffness(E1=E1, E2=E2, G12=G12, nu12=NU12, **args)


def test_invalid_ply_raises_value_error():
    with pytest.raises(ValueError, match="E2"):
        ply_reduced_stiffness(E1, -1.0, G12, NU12)
    with pytest.raises(ValueError, match="positive definite"):
        ply_reduced_stiffness(1e9, 1e9, 1e9, 1.2)
    with pytest.raises(ValueError, match="shape"):
        rotated_ply_stiffness(np.eye(2), 10.0)
