"""`model-info` and `export-model` commands of launch.py (docs/design.md sections 3, 10, 11).

`model_info(args)` builds the scenario's FE model and prints its size, first
natural frequencies, the uniform-voltage responses beside the paper's
Table III, the uncontrolled RMS of the target and the bounded least-squares
limit. `export_model(args)` writes the model as Matrix Market + model.json.
Both take an argparse namespace with ``scenario`` (name or TOML path) and
return a process exit code.
"""
from __future__ import annotations

import sys
import time
from dataclasses import dataclass

import numpy as np

from launcher import paper


@dataclass(frozen=True)
class ModelSummary:
    """Figures that `model_info` prints (SI units: m, Hz, V)."""

    name: str
    source: str
    n_nodes: int
    n_elements: int
    n_dof: int
    n_clamped_nodes: int
    n_inputs: int
    n_obs: int
    n_subsystems: int
    frequencies_hz: np.ndarray
    damping_ratios: np.ndarray
    gamma: float
    beta: float
    uniform: dict  # volts -> (rms_m, max_abs_m)
    uncontrolled_rms_m: float
    bvls: object  # plant.statics.BoundedLSResult
    eccentricity_m: float
    table3_eccentricity_m: float
    table3_bvls_rms_m: float
    build_s: float


def summarize(scenario_name: str, n_modes: int = 8) -> ModelSummary:
    """Build the scenario's model and compute the figures of `model_info`."""
    from plant.model import build_model
    from plant.scenario import load_scenario
    from plant.statics import bounded_least_squares, modal_damping_ratios, natural_frequencies, \
        static_influence_matrix, uniform_voltage_response

    sc = load_scenario(scenario_name)
    t0 = time.perf_counter()
    model = build_model(sc)
    build_s = time.perf_counter() - t0
    G = static_influence_matrix(model)
    uniform = {v: uniform_voltage_response(model, v, G) for v in paper.TABLE3}
    bvls = bounded_least_squares(model, G)
    # D scales linearly with e: the eccentricity at which 70 V gives the paper's
    # Table III RMS, and the bounded LS limit the actuators would then reach.
    e = sc.pzt.eccentricity_m
    e3 = e * paper.table3_rms_um(70) * 1e-6 / uniform[70][0]
    bvls3 = bounded_least_squares(model, G * (e3 / e))
    return ModelSummary(
        name=model.name, source=sc.source, n_nodes=int(model.nodes.shape[0]),
        n_elements=int(model.triangles.shape[0]), n_dof=model.n_dof,
        n_clamped_nodes=int(model.nodes.shape[0] - np.unique(model.dof_nodes).size),
        n_inputs=model.n_inputs, n_obs=model.n_obs, n_subsystems=model.n_subsystems,
        frequencies_hz=natural_frequencies(model, n_modes), damping_ratios=modal_damping_ratios(model, n_modes),
        gamma=model.rayleigh_gamma, beta=model.rayleigh_beta, uniform=uniform,
        uncontrolled_rms_m=bvls.uncontrolled_rms_m, bvls=bvls, eccentricity_m=e,
        table3_eccentricity_m=e3, table3_bvls_rms_m=bvls3.residual_rms_m, build_s=build_s,
    )


def _cells(*values: str) -> list:
    from rich.markup import escape

    return [escape(v) for v in values]


def _um(x: float) -> str:
    return f"{x * 1e6:.2f}"


def model_info(args) -> int:
    """Print the FE model's summary (docs/design.md section 10, `model-info`)."""
    from rich.console import Console
    from rich.table import Table

    from plant.scenario import ScenarioError

    console = Console(width=max(100, Console().width), highlight=False)
    try:
        s = summarize(args.scenario)
    except ScenarioError as exc:
        print(f"model-info: {exc}", file=sys.stderr)
        return 2

    console.print(f"[bold]Reflector FE model[/bold] '{s.name}'  ({s.source}; built in {s.build_s:.2f} s)")
    t = Table(title="Model", show_header=False, title_justify="left")
    t.add_column("item")
    t.add_column("value", justify="right")
    t.add_row(*_cells("nodes / DKT elements", f"{s.n_nodes} / {s.n_elements}"))
    t.add_row(*_cells("free DOFs (w, θx, θy per node)", f"{s.n_dof}"))
    t.add_row(*_cells("clamped hub nodes", f"{s.n_clamped_nodes}"))
    t.add_row(*_cells("actuators / subsystems", f"{s.n_inputs} / {s.n_subsystems}"))
    t.add_row(*_cells("observation points", f"{s.n_obs}"))
    t.add_row(*_cells("actuator eccentricity e", f"{s.eccentricity_m * 1e3:.2f} mm"))
    t.add_row(*_cells("Rayleigh γ [1/s] / β [s]", f"{s.gamma:.4g} / {s.beta:.4g}"))
    console.print(t)

    t = Table(title="Natural frequencies", title_justify="left")
    t.add_column("mode", justify="right")
    t.add_column("f [Hz]", justify="right")
    t.add_column("ζ Rayleigh", justify="right")
    for i, (f, z) in enumerate(zip(s.frequencies_hz, s.damping_ratios), start=1):
        t.add_row(*_cells(str(i), f"{f:.3f}", f"{z * 100:.2f} %"))
    console.print(t)

    t = Table(title="Uniform voltage on all actuators (paper Table III), static", title_justify="left")
    t.add_column("voltage", justify="right")
    t.add_column("RMS [µm]", justify="right")
    t.add_column("paper RMS [µm]", justify="right")
    t.add_column("model / paper", justify="right")
    t.add_column("max |w| [µm]", justify="right")
    for v, (r, mx) in s.uniform.items():
        p = paper.table3_rms_um(v)
        t.add_row(*_cells(f"{v} V", _um(r), f"{p:.1f}", f"{r * 1e6 / p:.2f}", _um(mx)))
    console.print(t)

    b = s.bvls
    t = Table(title="Shape control limit (target paraboloid, static)", title_justify="left")
    t.add_column("item")
    t.add_column("model", justify="right")
    t.add_column("paper", justify="right")
    t.add_row(*_cells("uncontrolled RMS of the target [µm]", _um(s.uncontrolled_rms_m), f"{paper.UNCONTROLLED_RMS_UM:.2f}"))
    t.add_row(*_cells("bounded LS limit, 0–150 V: RMS [µm]", _um(b.residual_rms_m), f"{paper.FIG7.final_um:.1f} (Fig. 7, DMPC)"))
    t.add_row(*_cells("bounded LS limit: max |residual| [µm]", _um(b.max_abs_m), ""))
    t.add_row(*_cells("bounded LS limit: reduction", f"{b.reduction * 100:.1f} %", f"{paper.FIG7.reduction_pct:.1f} % (Fig. 7)"))
    t.add_row(*_cells("bounded LS limit: inputs at a bound", f"{b.n_saturated} of {s.n_inputs}", ""))
    t.add_row(*_cells("bounded LS solver status", f"{b.status} ({'ok' if b.success else 'FAILED'})", ""))
    console.print(t)

    lines = [
        "Note: the paper's Table III cannot be matched at the same time as its 80 % reduction",
        "(docs/design.md section 3). This model keeps the achievable reduction:",
        f"  e = {s.eccentricity_m * 1e3:.2f} mm: limit {_um(b.residual_rms_m)} µm "
        f"({b.reduction * 100:.0f} % reduction), but 70 V gives {_um(s.uniform[70][0])} µm RMS "
        f"(paper {paper.table3_rms_um(70):.1f}).",
        f"  e = {s.table3_eccentricity_m * 1e3:.2f} mm: matches Table III at 70 V, but the limit is "
        f"{_um(s.table3_bvls_rms_m)} µm ({(1 - s.table3_bvls_rms_m / s.uncontrolled_rms_m) * 100:.0f} % reduction).",
    ]
    console.print("\n".join(lines), markup=False, soft_wrap=True)
    return 0


def export_model(args) -> int:
    """Write the scenario's model to ``args.out`` (docs/design.md section 10, `export-model`)."""
    from pathlib import Path

    from plant.model import build_model, save_model
    from plant.scenario import ScenarioError

    try:
        model = build_model(args.scenario)
    except ScenarioError as exc:
        print(f"export-model: {exc}", file=sys.stderr)
        return 2
    out = save_model(model, Path(args.out))
    files = sorted(p.name for p in out.iterdir() if p.suffix in (".mtx", ".json"))
    size = sum((out / f).stat().st_size for f in files)
    print(
        f"exported model '{model.name}' ({model.n_dof} DOFs, {model.n_inputs} actuators, {model.n_obs} observation "
        f"points, {model.n_subsystems} subsystems) to {out}: {len(files)} files, {size / 1e6:.1f} MB"
    )
    print("  " + " ".join(files))
    return 0
