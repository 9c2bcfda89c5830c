"""Figures of the experiments (paper Figs. 6–10): fields on the hexagon mesh, RMS
curves, voltage bars, iteration counts.

Every function takes plain arrays (SI units: m, s, V) and writes one PNG; the plotted values
are converted to µm where the axis or colour bar says so. matplotlib is imported lazily with
the Agg backend, so the numerical modules never depend on it; without it a figure raises
`FiguresUnavailable` (a `ConfigError`: `launch.py experiment` prints it as one line, exit 2).

Fields: `nodal_w(model, x)` maps a free-DOF vector x (n,) to the z-displacement of every mesh
node (n_nodes,) [m] (clamped nodes 0); `target_at_nodes` gives the paraboloid z_d at every node;
`field_figure` draws panels of such nodal fields with Gouraud-shaded `tripcolor` over the DKT
triangles (linear interpolation of w over each triangle), the inscribed circle (the region the
observation points cover) and the observation points.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from launcher.config import ConfigError
from plant.model import W

UM = 1e6
SUBSET_COLOURS = ("#d62728", "#1f77b4", "#2ca02c", "#9467bd", "#ff7f0e", "#17becf")
SUBSET_LETTERS = "ABCDEFGHIJ"


class FiguresUnavailable(ConfigError):
    """matplotlib, an optional dependency (the extra ``plot``), is not installed."""


def pyplot():
    """matplotlib.pyplot on the Agg backend, or FiguresUnavailable (one line) without it."""
    try:
        import matplotlib
    except ImportError:
        raise FiguresUnavailable(
            "the experiments' figures need matplotlib, which is not installed: "
            "pip install matplotlib (or the extra: pip install 'reflector-dmpc[plot]')") from None

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save(fig, path) -> Path:
    """Write ``fig`` to ``path`` (parents made, 130 dpi), close it, return the path."""
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=130)
    pyplot().close(fig)
    return out


def nodal_w(model, x: np.ndarray) -> np.ndarray:
    """z-displacement of every mesh node (n_nodes,) [m] from free-DOF values x (n,) [m, rad]."""
    x = np.asarray(x, dtype=float)
    if x.shape != (model.n_dof,):
        raise ValueError(f"x must have shape ({model.n_dof},), got {x.shape}")
    w = np.zeros(model.nodes.shape[0])
    sel = model.dof_kinds == W
    w[model.dof_nodes[sel]] = x[sel]
    return w


def target_at_nodes(model, focal_length_m: float) -> np.ndarray:
    """Target paraboloid z_d = r²/(4 f) at every mesh node (n_nodes,) [m] (docs/design.md section 3)."""
    r2 = np.sum(np.asarray(model.nodes, dtype=float) ** 2, axis=1)
    return r2 / (4.0 * float(focal_length_m))


def _circle_radius(model) -> float:
    nodes = np.asarray(model.nodes)
    return float(np.max(np.hypot(nodes[:, 0], nodes[:, 1]))) * np.cos(np.pi / 6)


def field_figure(model, panels, path, suptitle: str | None = None, *, symmetric=False,
                 shared_scale=False, ncols: int | None = None) -> Path:
    """Panels of nodal fields on the hexagon mesh, colour bar in µm, axes in m.

    ``panels``: list of (title, values (n_nodes,) [m]). Colour limits are taken from the nodes
    inside the inscribed circle (where the observation points are; the hexagon's corners lie
    outside the controlled region and are drawn with the colour bar's extensions); with
    ``symmetric`` the limits are ±max|v|; ``shared_scale`` uses one range for all panels.
    """
    plt = pyplot()
    nodes, tri = np.asarray(model.nodes), np.asarray(model.triangles)
    rc = _circle_radius(model)
    inside = np.hypot(nodes[:, 0], nodes[:, 1]) <= rc + 1e-9
    n = len(panels)
    ncols = ncols or min(n, 3)
    nrows = int(np.ceil(n / ncols))
    fig, axes = plt.subplots(nrows, ncols, figsize=(4.6 * ncols, 4.2 * nrows), squeeze=False)

    def limits(v):
        vi = v[inside] * UM
        if symmetric:
            a = float(np.max(np.abs(vi))) or 1.0
            return -a, a
        lo, hi = float(vi.min()), float(vi.max())
        return (lo, hi) if hi > lo else (lo - 1.0, hi + 1.0)

    shared = None
    if shared_scale:
        lims = [limits(np.asarray(v)) for _, v in panels]
        shared = (min(l[0] for l in lims), max(l[1] for l in lims))
    t = np.linspace(0, 2 * np.pi, 241)
    obs = nodes[model.obs_nodes]
    for ax, (title, v) in zip(axes.ravel(), panels):
        v = np.asarray(v, dtype=float) * UM
        lo, hi = shared if shared else limits(v / UM)
        cmap = "RdBu_r" if symmetric else "viridis"
        tpc = ax.tripcolor(nodes[:, 0], nodes[:, 1], tri, v, shading="gouraud", cmap=cmap,
                           vmin=lo, vmax=hi)
        ax.plot(rc * np.cos(t), rc * np.sin(t), color="k", lw=0.7, ls=":")
        ax.plot(obs[:, 0], obs[:, 1], ".", color="k", ms=1.2, alpha=0.5)
        extend = "neither"
        below, above = v.min() < lo - 1e-9, v.max() > hi + 1e-9
        if below and above:
            extend = "both"
        elif below:
            extend = "min"
        elif above:
            extend = "max"
        cb = fig.colorbar(tpc, ax=ax, shrink=0.85, extend=extend)
        cb.set_label("µm")
        ax.set_aspect("equal")
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
        ax.set_title(title, fontsize=9.5)
    for ax in axes.ravel()[n:]:
        ax.axis("off")
    if suptitle:
        fig.suptitle(suptitle, fontsize=11)
    fig.tight_layout()
    return save(fig, path)


def rms_curves_figure(curves, path, title: str, *, hlines=(), logy=False,
                      ylabel="RMS residual [µm]", reference: str | None = None) -> Path:
    """RMS residual over time: ``curves`` list of (label, t (K+1,) [s], rms (K+1,) [m]);
    ``hlines`` list of (label, value [m]) drawn dotted (e.g. static limits); the curve labelled
    ``reference`` is drawn thin, black and dashed on top, so a curve equal to it stays visible."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(8.0, 4.6))
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for j, (label, t, rms) in enumerate(curves):
        if label == reference:
            ax.plot(np.asarray(t), np.asarray(rms) * UM, lw=1.0, ls="--", color="k", label=label,
                    zorder=5)
        else:
            ax.plot(np.asarray(t), np.asarray(rms) * UM, lw=1.4, label=label,
                    color=colours[j % len(colours)])
    for j, (label, value) in enumerate(hlines):
        ax.axhline(value * UM, ls=":", lw=1.3, color=colours[j % len(colours)] if len(hlines) > 1
                   else "0.3", label=label)
    if logy:
        ax.set_yscale("log")
    ax.set_xlabel("time [s]")
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=10.5)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="upper right")
    fig.tight_layout()
    return save(fig, path)


def rms_with_fields_figure(model, t, rms, w_initial, w_final, path, title: str) -> Path:
    """Paper Fig. 7: RMS residual over time (µm) above the initial and final residual fields
    w − z_d on the mesh (n_nodes,) [m], each with its own colour bar in µm."""
    plt = pyplot()
    nodes, tri = np.asarray(model.nodes), np.asarray(model.triangles)
    rc = _circle_radius(model)
    inside = np.hypot(nodes[:, 0], nodes[:, 1]) <= rc + 1e-9
    fig = plt.figure(figsize=(10.5, 8.4))
    gs = fig.add_gridspec(2, 2, height_ratios=[0.8, 1.0])
    ax = fig.add_subplot(gs[0, :])
    ax.plot(np.asarray(t), np.asarray(rms) * UM, lw=1.5, color="C0")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("RMS residual [µm]")
    ax.grid(alpha=0.3)
    ax.set_title(title, fontsize=10.5)
    ax.annotate(f"{rms[0] * UM:.1f} µm", (t[0], rms[0] * UM), textcoords="offset points",
                xytext=(8, -4), fontsize=8.5)
    ax.annotate(f"{rms[-1] * UM:.1f} µm", (t[-1], rms[-1] * UM), textcoords="offset points",
                xytext=(-50, 8), fontsize=8.5)
    tt = np.linspace(0, 2 * np.pi, 241)
    for j, (label, v) in enumerate((("initial residual w − z_d (t = 0)", w_initial),
                                    (f"final residual w − z_d (t = {t[-1]:.2f} s)", w_final))):
        a = fig.add_subplot(gs[1, j])
        v = np.asarray(v) * UM
        vi = v[inside]
        lo, hi = float(vi.min()), float(vi.max())
        tpc = a.tripcolor(nodes[:, 0], nodes[:, 1], tri, v, shading="gouraud", cmap="RdBu_r",
                          vmin=-max(abs(lo), abs(hi)), vmax=max(abs(lo), abs(hi)))
        a.plot(rc * np.cos(tt), rc * np.sin(tt), color="k", lw=0.7, ls=":")
        cb = fig.colorbar(tpc, ax=a, shrink=0.85,
                          extend="both" if (v.min() < -max(abs(lo), abs(hi)) or
                                            v.max() > max(abs(lo), abs(hi))) else "neither")
        cb.set_label("µm")
        a.set_aspect("equal")
        a.set_xlabel("x [m]")
        a.set_ylabel("y [m]")
        a.set_title(label, fontsize=9.5)
    fig.tight_layout()
    return save(fig, path)


def voltage_figure(u_final, subsystem, t, u_hist, subset: int, path, title: str) -> Path:
    """Paper Fig. 8: (a) voltages at convergence (m,) [V] as bars coloured by subset
    (``subsystem`` (m,) ids 1..S, letters A.. as in the paper); (b) the voltage history
    u_hist (K+1, m) [V] of the actuators of ``subset`` over t (K+1,) [s]."""
    plt = pyplot()
    u_final = np.asarray(u_final, dtype=float)
    subsystem = np.asarray(subsystem)
    fig, (a, b) = plt.subplots(2, 1, figsize=(9.0, 7.2))
    idx = np.arange(u_final.size)
    cols = [SUBSET_COLOURS[(int(s) - 1) % len(SUBSET_COLOURS)] for s in subsystem]
    a.bar(idx + 1, u_final, color=cols)
    for s in np.unique(subsystem):
        mem = idx[subsystem == s]
        a.text(mem.mean() + 1, 157, f"{SUBSET_LETTERS[int(s) - 1]} (agent {int(s)})",
               ha="center", fontsize=8.5, color=SUBSET_COLOURS[(int(s) - 1) % 6])
    a.set_ylim(0, 168)
    a.set_xlim(0.3, u_final.size + 0.7)
    a.set_xticks(idx + 1)
    a.tick_params(axis="x", labelsize=7)
    a.axhline(150, color="0.4", lw=0.8, ls="--")
    a.set_xlabel("actuator (input index)")
    a.set_ylabel("voltage [V]")
    a.set_title("(a) " + title, fontsize=10)
    mem = idx[subsystem == subset]
    u_hist = np.asarray(u_hist, dtype=float)
    for j in mem:
        b.step(np.asarray(t), u_hist[:, j], where="post", lw=1.2, label=f"actuator {j + 1}")
    b.set_ylim(-5, 155)
    b.set_xlabel("time [s]")
    b.set_ylabel("voltage [V]")
    b.set_title(f"(b) voltage history of subset {SUBSET_LETTERS[subset - 1]} (agent {subset}, "
                "command held over each period)", fontsize=10)
    b.grid(alpha=0.3)
    b.legend(fontsize=8, ncol=len(mem), loc="lower right")
    fig.tight_layout()
    return save(fig, path)


def iterations_figure(k, iterations, pmax: int, path, title: str, rho=None, eps=None) -> Path:
    """Paper Fig. 9: cooperative iterations per sampling step (k (K,), iterations (K,)); with
    ``rho`` (K,) [V] a second panel shows max_i ρ_i at the last iteration of each step against
    the convergence threshold ``eps`` (how far from converged a step stopped)."""
    plt = pyplot()
    from matplotlib.ticker import MaxNLocator

    n = 2 if rho is not None else 1
    fig, axes = plt.subplots(n, 1, figsize=(8.0, 3.3 * n), sharex=True, squeeze=False)
    ax = axes[0, 0]
    ax.bar(np.asarray(k), np.asarray(iterations), width=1.0, color="C0")
    ax.axhline(pmax, color="C3", ls="--", lw=1.0, label=f"p_max = {pmax}")
    ax.set_ylabel("iterations")
    ax.set_ylim(0, pmax * 1.4 + 1)                 # the legend above p_max, over no bar
    ax.yaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_title(title, fontsize=10.5)
    ax.legend(fontsize=8, loc="upper right")
    ax.grid(alpha=0.3, axis="y")
    if rho is not None:
        b = axes[1, 0]
        b.semilogy(np.asarray(k), np.maximum(np.asarray(rho, dtype=float), 1e-16), lw=1.0, color="C0",
                   label="max_i ρ_i at the last iteration")
        if eps is not None:
            b.axhline(eps, color="C3", ls="--", lw=1.0, label=f"ε = {eps:g} V")
        b.set_ylabel("ρ [V]")
        b.grid(alpha=0.3, which="both")
        b.legend(fontsize=8, loc="upper right")
    axes[-1, 0].set_xlabel("sampling step k")
    fig.tight_layout()
    return save(fig, path)


def sampled_rms_figure(cases, path, title: str, *, hline=None) -> Path:
    """RMS between and at the samples: ``cases`` list of (label, t_fine [s], rms_fine [m],
    t_samples [s], rms_samples [m]); the fine curve is a line, the samples dots of the same
    colour. ``hline`` (label, value [m]) is drawn dashed."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(8.5, 4.6))
    for j, (label, tf, rf, ts, rs) in enumerate(cases):
        c = f"C{j}"
        ax.plot(np.asarray(tf), np.asarray(rf) * UM, lw=1.0, color=c,
                label=f"{label}: between samples")
        ax.plot(np.asarray(ts), np.asarray(rs) * UM, "o", ms=2.5, color=c,
                label=f"{label}: at the samples")
    if hline is not None:
        ax.axhline(hline[1] * UM, ls="--", lw=1.0, color="0.3", label=hline[0])
    ax.set_xlabel("time [s]")
    ax.set_ylabel("RMS residual [µm]")
    ax.set_title(title, fontsize=10.5)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7.5, loc="upper right")
    fig.tight_layout()
    return save(fig, path)
