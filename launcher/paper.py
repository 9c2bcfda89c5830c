"""The paper's numbers, once (docs/design.md section 11): what every table, summary and report
sets beside ours. Residuals in µm, CPU times in ms, voltages in V, times in s.

Read them as ``paper.TABLE4["DMPC"]``; nothing else in the repository writes one of these
values as a literal (the prose of the experiments formats them from here).
"""
from __future__ import annotations

from typing import NamedTuple

#: Table III (and Fig. 6), uniform voltage on all actuators, static: voltage [V] →
#: (max |w| experiment, max |w| numerical, RMS experiment, RMS numerical) [µm].
TABLE3 = {
    30: (102.51, 108.99, 55.32, 57.91),
    70: (273.81, 254.32, 139.53, 135.12),
    140: (524.56, 508.64, 262.31, 270.24),
}


def table3_rms_um(voltage) -> float:
    """Table III's numerical RMS [µm] at ``voltage`` [V] (the column our model is set beside)."""
    return TABLE3[voltage][3]


#: The uncontrolled residual (u = 0): RMS and max |residual| over the observation points [µm].
UNCONTROLLED_RMS_UM = 158.37
UNCONTROLLED_MAX_UM = 289.00

#: Table IV: method → (final RMS residual [µm], on-line CPU time per step [ms]).
TABLE4 = {"LS": (69.84, 3.78), "PSO": (84.77, 46.50), "CMPC": (26.97, 41.36),
          "DMPC": (30.32, 8.20)}

#: Table V, DMPC with exterior free: case → final RMS residual [µm] (case 1: every controller at
#: level 1, case 2: controller 1 at level 2, the rest at 1, case 3: every controller at level 2).
TABLE5 = {"uncontrolled": UNCONTROLLED_RMS_UM, "CMPC": TABLE4["CMPC"][0], "case 1": 30.32,
          "case 2": 29.35, "case 3": 27.71}

#: Table VI, failed controllers: the failed agents → (max |residual|, RMS residual) [µm].
TABLE6 = {(): (71.87, 30.32), (1,): (178.14, 72.83), (1, 3): (187.96, 84.94),
          (1, 2, 4): (252.94, 94.56)}


class Fig7(NamedTuple):
    """Fig. 7's RMS residual, 1.58e-4 m → 3.03e-5 m: in µm, and the reduction it gives [%]
    (the paper's text rounds it to 80.8 %)."""

    initial_um: float
    final_um: float
    reduction_pct: float


FIG7 = Fig7(initial_um=158.0, final_um=30.3, reduction_pct=80.82)

#: The actuators' voltage range [V] (the amplifiers' bounds).
VOLTAGE_RANGE_V = (0.0, 150.0)

#: The MPC of the paper's experiments (tables III–VI, figs. 7–10): one held input block over
#: HORIZON_S = 0.16 s, N = 10 prediction points, the paper's convex combination (eq. 34,
#: ε = 1e-8) — the experiments' rows labelled "paper's settings" (`Options.paper_config`);
#: every row that says only "DMPC" is the default DMPC of `launch.py run` (docs/design.md
#: section 5).
MPC = dict(points=10, blocks=1, combine="jacobi")
HORIZON_S = 0.16
