"""`launch.py plot RUN_DIR` (and `run --plot`): pictures of one run directory, in RUN_DIR/plots/.

From summary.json, trajectory.npz and telemetry.jsonl (launcher/results.py) four PNGs:

- ``rms.png``: the true RMS residual [µm] against time [s], with the bounded least-squares
  (static) limit and, when the summary holds it (``floor_first_second_mean_m``), the
  first-second floor of launcher/experiments/floor.py;
- ``voltages.png``: every actuator's applied voltage [V] against time [s], one panel per
  subsystem (sector; one agent each);
- ``surface.png``: the residual w − z_d [µm] on the mesh at the start (the flat plate, −z_d)
  and at the end (the settled plate under the last command, as in Fig. 7);
- ``steps.png``: cooperative iterations and the coordinator's step time [ms] per step.

Every time axis marks the drills (``--kill``, ``--restart``, ``--hang``: vertical lines at their
step) and the coordinator's events (an agent dead, late or missing, the coordinator lost or
back). Pure functions of the arrays draw (`rms_figure` …); `plot_run` reads the files.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from launcher import figures
from launcher.config import ConfigError

UM = 1e6
PLOT_DIR = "plots"
FILES = ("rms.png", "voltages.png", "surface.png", "steps.png")

#: events of telemetry.jsonl that are drawn (the others, such as an agent joining, are routine)
MARKED_EVENTS = ("agent-dead", "agent-late", "agent-missing-at-start", "coordinator-lost",
                 "coordinator-back", "started-without-agents")
DRILL_COLOURS = {"kill": "#d62728", "restart": "#2ca02c", "hang": "#ff7f0e"}


@dataclass(frozen=True)
class Mark:
    """One vertical line on the time axes: at step ``k``, ``label`` (e.g. "kill 3"),
    ``drill`` True for an asked-for drill (solid), False for an event the coordinator saw."""

    k: int
    label: str
    colour: str
    drill: bool


def run_marks(config: dict, records: list) -> list[Mark]:
    """The drills of the run's ``config`` (summary.json; ``kill``/``restart``/``hang`` as
    "I@K") and the `MARKED_EVENTS` of its telemetry ``records``, those of one step and kind
    joined into one mark ("agent-dead 1, 3")."""
    marks = []
    for drill in ("kill", "restart", "hang"):
        for text in config.get(drill) or ():
            who, _, step = str(text).partition("@")
            marks.append(Mark(int(step), f"{drill} {who}", DRILL_COLOURS[drill], True))
    seen: dict = {}
    for r in records:
        if r.get("kind") == "event" and r.get("event") in MARKED_EVENTS and "k" in r:
            seen.setdefault((int(r["k"]), r["event"]), []).append(r.get("agent"))
    for (k, name), who in sorted(seen.items()):
        ids = ", ".join(str(a) for a in sorted({a for a in who if a is not None}))
        marks.append(Mark(k, f"{name} {ids}".strip(), "0.35", False))
    return marks


def _draw_marks(ax, marks, ts: float, *, labels: bool) -> None:
    """Vertical lines at t = k·ts [s] (or at k when ``ts`` is None); with ``labels`` each is
    named at the top of ``ax``."""
    for j, m in enumerate(marks):
        x = m.k * ts if ts is not None else m.k
        ax.axvline(x, color=m.colour, lw=1.2 if m.drill else 0.9, ls="-" if m.drill else ":",
                   zorder=1)
        if labels:
            ax.annotate(m.label, (x, 1.0), xycoords=("data", "axes fraction"),
                        xytext=(3, -10 - 10 * (j % 3)), textcoords="offset points",
                        fontsize=7.5, color=m.colour, va="top",
                        bbox=dict(boxstyle="round,pad=0.15", fc="white", ec="none", alpha=0.8))


def rms_figure(t, rms_m, path, title: str, *, limit_m=None, floor_m=None, plant_limit_m=None,
               marks=(), ts=None) -> Path:
    """RMS residual [µm] over time t (K+1,) [s] from rms_m (K+1,) [m], the static ``limit_m``
    (of the model), ``plant_limit_m`` (of a plant that is not the model) and the ``floor_m``
    [m] as dashed lines, the initial and final values written at the curve's ends."""
    plt = figures.pyplot()
    t, r = np.asarray(t, dtype=float), np.asarray(rms_m, dtype=float) * UM
    fig, ax = plt.subplots(figsize=(9.0, 4.8))
    ax.plot(t, r, lw=1.6, color="C0", label="true RMS residual at the observation points",
            zorder=3)
    if limit_m is not None:
        ax.axhline(limit_m * UM, color="k", ls="--", lw=1.0,
                   label=f"static limit (bounded least squares) {limit_m * UM:.2f} µm")
    if plant_limit_m is not None:
        ax.axhline(plant_limit_m * UM, color="C3", ls="--", lw=1.0,
                   label=f"static limit of this run's plant {plant_limit_m * UM:.2f} µm")
    if floor_m is not None:
        ax.axhline(floor_m * UM, color="C2", ls="-.", lw=1.0,
                   label=f"first-second floor {floor_m * UM:.2f} µm")
    ax.annotate(f"{r[0]:.1f} µm", (t[0], r[0]), xytext=(6, -4), textcoords="offset points",
                fontsize=9)
    ax.annotate(f"{r[-1]:.2f} µm", (t[-1], r[-1]), xytext=(-48, 8), textcoords="offset points",
                fontsize=9)
    _draw_marks(ax, marks, ts, labels=True)
    ax.set_ylim(0, max(float(np.max(r)) * 1.08, 1.0))
    ax.set_xlim(t[0], t[-1] if t[-1] > t[0] else t[0] + 1.0)
    ax.set_xlabel("time [s]")
    ax.set_ylabel("RMS residual [µm]")
    ax.set_title(title, fontsize=10.5)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8.5, loc="center right", framealpha=0.9)   # the curve: top left, bottom
    fig.tight_layout()
    return figures.save(fig, path)


def voltages_figure(t, u, subsystem, path, title: str, *, u_range=(0.0, 150.0), marks=(),
                    ts=None) -> Path:
    """Applied voltages u (K+1, m) [V] over t (K+1,) [s], one panel per subsystem id of
    ``subsystem`` (m,), each actuator a line (held over each period), the box dashed."""
    plt = figures.pyplot()
    t, u, subsystem = np.asarray(t, dtype=float), np.asarray(u, dtype=float), np.asarray(subsystem)
    ids = [int(s) for s in np.unique(subsystem)]
    ncols = 3 if len(ids) > 4 else min(len(ids), 2)
    nrows = int(np.ceil(len(ids) / ncols))
    fig, axes = plt.subplots(nrows, ncols, figsize=(4.4 * ncols, 3.0 * nrows), sharex=True,
                             sharey=True, squeeze=False)
    lo, hi = u_range
    for ax, s in zip(axes.ravel(), ids):
        for j in np.flatnonzero(subsystem == s):
            ax.step(t, u[:, j], where="pre", lw=1.0, label=f"{j + 1}")
        for v in (lo, hi):
            ax.axhline(v, color="0.5", lw=0.7, ls="--")
        _draw_marks(ax, marks, ts, labels=False)
        ax.set_title(f"subsystem {s} (agent {s})", fontsize=9)
        ax.set_ylim(lo - 0.05 * (hi - lo), hi + 0.25 * (hi - lo))    # room for the legend
        ax.legend(title="actuator", title_fontsize=7, fontsize=7, ncol=6, loc="upper center",
                  framealpha=0.9, handlelength=1.2, columnspacing=0.8, borderpad=0.3)
        ax.grid(alpha=0.3)
    for ax in axes[-1]:
        ax.set_xlabel("time [s]")
    for ax in axes[:, 0]:
        ax.set_ylabel("voltage [V]")
    for ax in axes.ravel()[len(ids):]:
        ax.axis("off")
    fig.suptitle(title, fontsize=10.5)
    fig.tight_layout()
    return figures.save(fig, path)


def steps_figure(k, iterations, step_ms, path, title: str, *, pmax=None, marks=()) -> Path:
    """Iterations (K,) and step time step_ms (K,) [ms] per sampling step k (K,)."""
    plt = figures.pyplot()
    from matplotlib.ticker import MaxNLocator

    k = np.asarray(k)
    fig, (a, b) = plt.subplots(2, 1, figsize=(9.0, 5.6), sharex=True)
    a.bar(k, np.asarray(iterations), width=1.0, color="C0")
    if pmax is not None:
        a.axhline(pmax, color="C3", ls="--", lw=1.0, label=f"p_max = {pmax}")
        a.legend(fontsize=8, loc="center right")
    a.yaxis.set_major_locator(MaxNLocator(integer=True))
    a.set_ylabel("iterations")
    a.set_title(title, fontsize=10.5)
    a.grid(alpha=0.3, axis="y")
    ms = np.asarray(step_ms, dtype=float)
    b.plot(k, ms, lw=1.0, color="C1", marker="." if k.size < 60 else None)
    b.axhline(float(np.median(ms)), color="0.3", ls="--", lw=0.9,
              label=f"median {np.median(ms):.2f} ms")
    b.set_ylabel("step time [ms]")
    b.set_xlabel("sampling step k")
    b.set_ylim(0, float(np.max(ms)) * 1.1 if ms.size else 1.0)
    b.grid(alpha=0.3)
    b.legend(fontsize=8, loc="upper right")
    for ax in (a, b):
        _draw_marks(ax, marks, None, labels=ax is a)
    fig.tight_layout()
    return figures.save(fig, path)


def read_run(run_dir) -> tuple[dict, dict, list]:
    """(summary, trajectory arrays, telemetry records) of a run directory; ConfigError (one
    line) if it is not one."""
    d = Path(run_dir)
    if not (d / "summary.json").is_file() or not (d / "trajectory.npz").is_file():
        raise ConfigError(f"{d}: not a finished run directory (it needs summary.json and "
                          "trajectory.npz, written when a run ends)")
    try:
        summary = json.loads((d / "summary.json").read_text())
        with np.load(d / "trajectory.npz") as z:
            traj = {name: z[name] for name in z.files}
    except (ValueError, OSError) as e:
        raise ConfigError(f"{d}: cannot read the run: {e}") from None
    records = []
    if (d / "telemetry.jsonl").is_file():
        for line in (d / "telemetry.jsonl").read_text().splitlines():
            try:
                records.append(json.loads(line))
            except json.JSONDecodeError:
                continue                       # a run cut short may leave half a line
    return summary, traj, records


def plot_run(run_dir, model=None) -> list[Path]:
    """Draw `FILES` of ``run_dir`` into ``run_dir``/plots; ``model`` (the run's, else loaded
    from the summary's scenario) gives the sectors and the mesh. Returns the paths."""
    from launcher.config import RunConfig
    from launcher.experiments.study import static_field, target_nodes
    from launcher.system import load_run_model

    summary, traj, records = read_run(run_dir)
    conf = summary.get("config") or {}
    try:        # the model and the period are all the figures need of the run's options
        cfg = RunConfig(scenario=conf.get("scenario", "paper"), ts=conf.get("ts", 0.02))
    except ConfigError as e:
        raise ConfigError(f"{run_dir}/summary.json: {e}") from None
    model = load_run_model(cfg) if model is None else model
    out = Path(run_dir) / PLOT_DIR
    marks = run_marks(conf, records)
    name = (f"{summary['controller'].upper()}, {summary['agents']} agents, "
            f"{summary['steps']} steps ({summary['transport']})" if summary["agents"]
            else f"{summary['controller'].upper()}, {summary['steps']} steps")
    t, ts = traj["t"], cfg.ts
    paths = [rms_figure(t, traj["rms_m"], out / "rms.png", f"{name}: RMS residual over time",
                        limit_m=summary.get("bvls_limit_rms_m"),
                        floor_m=summary.get("floor_first_second_mean_m"),
                        plant_limit_m=(summary.get("plant") or {}).get("bvls_limit_rms_m"),
                        marks=marks, ts=ts)]
    paths.append(voltages_figure(t, traj["u"], model.actuator_subsystem, out / "voltages.png",
                                 f"{name}: applied voltages (dashed: the actuators' range)",
                                 u_range=(float(model.u_min), float(model.u_max)), marks=marks,
                                 ts=ts))
    zt = target_nodes(model, cfg)
    w_end = static_field(model, traj["u"][-1])
    nominal = "" if not summary.get("plant") else " (the nominal model's; the run's plant differs)"
    paths.append(figures.field_figure(
        model, [("start (t = 0 s): plate at rest, w − z_d = −z_d", -zt),
                (f"end (t = {t[-1]:.2f} s): settled under the last command, w − z_d",
                 w_end - zt)],
        out / "surface.png",
        f"{name}: surface error w − z_d [µm]{nominal} (dots: observation points)",
        symmetric=True, ncols=2))
    steps = [r for r in records if r.get("kind") == "step"]
    if steps:
        paths.append(steps_figure([r["k"] for r in steps], [r["iterations"] for r in steps],
                                  [r["step_ms"] for r in steps], out / "steps.png",
                                  f"{name}: cooperative iterations and step time per step",
                                  pmax=conf.get("pmax")
                                  if summary["controller"] in ("dmpc", "cmpc") else None,
                                  marks=marks))
    return paths


def plot_main(args) -> int:
    """CLI handler of `launch.py plot RUN_DIR`: the PNGs' paths on stdout."""
    for p in plot_run(args.run_dir):
        print(p)
    return 0
