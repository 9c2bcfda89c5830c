"""Figures of the reflector model (docs/model.md): the layout plot of mesh,
sectors, hub clamp, actuators (numbered) and observation points.

    python -m plant.figures [--scenario paper] [--out docs/figures/layout.png]

matplotlib is imported lazily (Agg backend), so the numerical modules never
depend on it.
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

_SECTOR_COLOURS = ("#d62728", "#1f77b4", "#2ca02c", "#9467bd", "#ff7f0e", "#17becf")


def layout_figure(model, path, title: str | None = None) -> Path:
    """Draw the model's layout to a PNG at ``path``; returns the path.

    ``model``: a `plant.model.ReflectorModel` built from a mesh (with elements).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D

    nodes, tri = model.nodes, model.triangles
    r_hex = float(np.max(np.hypot(nodes[:, 0], nodes[:, 1])))
    apothem = r_hex * np.cos(np.pi / 6)
    fig, ax = plt.subplots(figsize=(9.5, 9.0), dpi=150)
    ax.triplot(nodes[:, 0], nodes[:, 1], tri, color="#d0d0d0", lw=0.4, zorder=1)

    ang = np.deg2rad(-30 + 60 * np.arange(7))
    ax.plot(r_hex * np.cos(ang), r_hex * np.sin(ang), color="k", lw=1.4, zorder=2)
    for a in ang[:6]:  # sector boundaries
        ax.plot([0, r_hex * np.cos(a)], [0, r_hex * np.sin(a)], color="#555555", lw=1.0, ls="--", zorder=2)
    t = np.linspace(0, 2 * np.pi, 361)
    ax.plot(apothem * np.cos(t), apothem * np.sin(t), color="#888888", lw=0.8, ls=":", zorder=2)
    for k in range(6):  # sector labels, near the outer edge on the centre line
        phi = np.deg2rad(60 * k)
        ax.text(0.355 * np.cos(phi) * apothem / 0.327, 0.355 * np.sin(phi) * apothem / 0.327, f"S{k + 1}",
                ha="center", va="center", fontsize=13, fontweight="bold", color=_SECTOR_COLOURS[k], zorder=6)

    free_nodes = np.unique(model.dof_nodes)
    clamped = np.setdiff1d(np.arange(nodes.shape[0]), free_nodes)
    ax.plot(nodes[clamped, 0], nodes[clamped, 1], "s", color="k", ms=4, zorder=4)
    obs = nodes[model.obs_nodes]
    ax.plot(obs[:, 0], obs[:, 1], "o", color="#404040", mfc="white", ms=3.2, mew=0.8, zorder=3)

    for j, ((a, b), s) in enumerate(zip(model.actuator_nodes, model.actuator_subsystem)):
        p, q = nodes[a], nodes[b]
        c = _SECTOR_COLOURS[(int(s) - 1) % 6]
        ax.plot([p[0], q[0]], [p[1], q[1]], color=c, lw=3.2, solid_capstyle="butt", zorder=5)
        ax.plot([p[0], q[0]], [p[1], q[1]], "o", color=c, ms=3.5, zorder=5)
        mid = 0.5 * (p + q)
        tvec = (q - p) / np.linalg.norm(q - p)
        nvec = np.array([-tvec[1], tvec[0]])
        if nvec @ mid < 0:  # label on the outward side of the actuator
            nvec = -nvec
        lab = mid + 0.016 * nvec
        ax.text(lab[0], lab[1], str(j + 1), ha="center", va="center", fontsize=8, color=c, zorder=7,
                bbox=dict(boxstyle="round,pad=0.12", fc="white", ec="none", alpha=0.85))

    handles = [
        Line2D([], [], color=_SECTOR_COLOURS[0], lw=3.2, label="actuator (colour = subsystem, number = input index)"),
        Line2D([], [], ls="none", marker="o", color="#404040", mfc="white", ms=4, label=f"observation point ({model.n_obs})"),
        Line2D([], [], ls="none", marker="s", color="k", ms=4, label=f"clamped hub node ({clamped.size})"),
        Line2D([], [], color="#555555", lw=1.0, ls="--", label="sector boundary"),
        Line2D([], [], color="#888888", lw=0.8, ls=":", label=f"inscribed circle r = {apothem:.3f} m"),
    ]
    ax.legend(handles=handles, loc="upper center", bbox_to_anchor=(0.5, -0.06), ncol=2, fontsize=8.5, frameon=False)
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    lim = r_hex * 1.06
    ax.set_xlim(-lim, lim)
    ax.set_ylim(-lim * 0.97, lim * 0.97)
    ax.set_title(title or f"Reflector '{model.name}': {tri.shape[0]} DKT elements, {model.n_dof} DOFs, "
                 f"{model.n_inputs} actuators in {model.n_subsystems} sectors", fontsize=10.5)
    fig.tight_layout()
    out = Path(path)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out)
    plt.close(fig)
    return out


def main(argv=None) -> int:
    from plant.model import build_model

    ap = argparse.ArgumentParser(description="Draw the reflector layout figure.")
    ap.add_argument("--scenario", default="paper")
    ap.add_argument("--out", default="docs/figures/layout.png")
    args = ap.parse_args(argv)
    print(layout_figure(build_model(args.scenario), args.out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
