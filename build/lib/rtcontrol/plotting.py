"""PNG plots of trajectories, the robot and direct-kinematics errors (matplotlib, Agg backend).

Figures are built with matplotlib's object API on an Agg canvas, never through pyplot's global
state, so plotting works without a display and from any thread. Import cost is paid only by
the commands that plot.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from rtcontrol.core.kinematics import Kinematics, Unreachable

AXIS_LABELS = ("x", "y", "psi")


def new_figure(width: float, height: float) -> Figure:
    fig = Figure(figsize=(width, height), dpi=100, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def save(fig: Figure, path: str | Path) -> Path:
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(p, dpi=110)
    return p


def draw_robot(ax: Any, kin: Kinematics, X: Sequence[float], *, color: str = "C0", alpha: float = 1.0,
               frame: bool = True, label: str | None = None) -> bool:
    """Draw the 4-RRR at pose X (frame, drive axes, proximal and distal arms, platform).

    Returns False (and draws nothing but the frame) when the pose cannot be assembled.
    """
    A = np.array(kin.A)
    if frame:
        sq = np.vstack([A, A[:1]])
        ax.plot(sq[:, 0], sq[:, 1], color="0.75", lw=0.8, ls=":")
        ax.plot(A[:, 0], A[:, 1], "s", color="0.3", ms=6)
    try:
        q = kin.ik(float(X[0]), float(X[1]), float(X[2]))
    except Unreachable:
        return False
    B = np.array(kin.elbows(q))
    C = np.array(kin.attachment_points(float(X[0]), float(X[1]), float(X[2])))
    for i in range(4):
        ax.plot([A[i, 0], B[i, 0]], [A[i, 1], B[i, 1]], color=color, lw=2.2, alpha=alpha,
                solid_capstyle="round")
        ax.plot([B[i, 0], C[i, 0]], [B[i, 1], C[i, 1]], color=color, lw=1.2, alpha=alpha)
    ax.plot(B[:, 0], B[:, 1], "o", color=color, ms=3, alpha=alpha)
    plat = np.vstack([C, C[:1]])
    ax.fill(plat[:, 0], plat[:, 1], color=color, alpha=0.25 * alpha)
    ax.plot(plat[:, 0], plat[:, 1], color=color, lw=1.0, alpha=alpha, label=label)
    ax.plot([X[0]], [X[1]], "+", color=color, ms=7, alpha=alpha)
    return True


def _workspace_box(ax: Any, kin: Kinematics) -> None:
    lim = kin.params.limits
    x0, x1 = lim.x
    y0, y1 = lim.y
    ax.plot([x0, x1, x1, x0, x0], [y0, y0, y1, y1, y0], color="C3", lw=0.8, ls="--", label="workspace")


def plot_path(traj: Any, kin: Kinematics | None, path: str | Path, *, robots: int = 4,
              title: str = "") -> Path:
    """Path in the plane with the robot drawn at a few instants (the paper's Figures 3 and 7)."""
    fig = new_figure(11.5, 5.6)
    ax_full, ax_zoom = fig.subplots(1, 2)
    X = traj.X
    for ax, full in ((ax_full, True), (ax_zoom, False)):
        if kin is not None and full:
            idx = np.unique(np.linspace(0, len(X) - 1, max(2, robots)).round().astype(int))
            for m, k in enumerate(idx):
                draw_robot(ax, kin, X[k], color=f"C{m % 10}", alpha=0.8, frame=(m == 0),
                           label=f"t = {traj.t[k]:.2f} s")
        if kin is not None:
            _workspace_box(ax, kin)
        ax.plot(X[:, 0], X[:, 1], color="k", lw=1.4, label="path" if full else None)
        for seg in traj.segments:
            p = X[seg.k0]
            ax.plot([p[0]], [p[1]], "o", color="k", ms=4)
            if not full:
                ax.annotate(f"{seg.index + 1}", (p[0], p[1]), textcoords="offset points", xytext=(4, 4),
                            fontsize=8)
        ax.plot([X[-1, 0]], [X[-1, 1]], "x", color="k", ms=7)
        ax.set_aspect("equal")
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
        ax.grid(True, lw=0.3)
    if kin is not None:
        ax_full.legend(fontsize=7, loc="upper right")
        lim = kin.params.limits
        pad = 0.02
        ax_zoom.set_xlim(lim.x[0] - pad, lim.x[1] + pad)
        ax_zoom.set_ylim(lim.y[0] - pad, lim.y[1] + pad)
    ax_full.set_title("robot at a few instants")
    ax_zoom.set_title("path in the workspace (dots: segment starts)")
    if title:
        fig.suptitle(title)
    return save(fig, path)


def plot_time_series(traj: Any, path: str | Path, *, title: str = "") -> Path:
    """x, y, psi and their first and second derivatives over time (the paper's Figure 4)."""
    fig = new_figure(12.0, 7.5)
    axes = fig.subplots(3, 3, sharex=True)
    t = traj.t
    rows = ((traj.X, ("m", "m", "rad"), "position"), (traj.Xd, ("m/s", "m/s", "rad/s"), "velocity"),
            (traj.Xdd, ("m/s^2", "m/s^2", "rad/s^2"), "acceleration"))
    names = (("x", "y", "psi"), ("xd", "yd", "psid"), ("xdd", "ydd", "psidd"))
    for r, (data, units, _) in enumerate(rows):
        for c in range(3):
            ax = axes[r][c]
            ax.plot(t, data[:, c], lw=1.2, color=f"C{c}")
            for seg in traj.segments[1:]:
                ax.axvline(seg.t0, color="0.6", lw=0.6, ls=":")
            ax.set_ylabel(f"{names[r][c]} [{units[c]}]")
            ax.grid(True, lw=0.3)
    for c in range(3):
        axes[2][c].set_xlabel("t [s]")
    fig.suptitle(title or "trajectory: positions, velocities, accelerations (dotted: segment joins)")
    return save(fig, path)


def plot_speed(traj: Any, path: str | Path, *, title: str = "") -> Path:
    """Path speed |v| and rate |psid| with the tangential path acceleration."""
    fig = new_figure(10.0, 4.2)
    ax1, ax2 = fig.subplots(1, 2)
    speed = np.hypot(traj.Xd[:, 0], traj.Xd[:, 1])
    acc = np.hypot(traj.Xdd[:, 0], traj.Xdd[:, 1])
    ax1.plot(traj.t, speed, label="|v| [m/s]")
    ax1.plot(traj.t, np.abs(traj.Xd[:, 2]), label="|psid| [rad/s]")
    ax2.plot(traj.t, acc, label="|a| [m/s^2]", color="C2")
    ax2.plot(traj.t, np.abs(traj.Xdd[:, 2]), label="|psidd| [rad/s^2]", color="C3")
    for ax in (ax1, ax2):
        for seg in traj.segments[1:]:
            ax.axvline(seg.t0, color="0.6", lw=0.6, ls=":")
        ax.set_xlabel("t [s]")
        ax.grid(True, lw=0.3)
        ax.legend(fontsize=8)
    fig.suptitle(title or "speed and acceleration magnitudes")
    return save(fig, path)


def plot_dk_errors(t: np.ndarray, errors: Mapping[str, np.ndarray], path: str | Path, *,
                   title: str = "") -> Path:
    """Errors x_d - x of each direct-kinematics method over time (the paper's Figures 8 and 9).

    errors[name] is (n, 3): x, y in m (plotted in um), psi in rad (plotted in mrad). Each method
    gets its own row and scale, since their errors differ by orders of magnitude.
    """
    names = list(errors)
    fig = new_figure(11.0, 1.9 * len(names) + 1.0)
    axes = np.atleast_2d(fig.subplots(len(names), 2, sharex=True, squeeze=False))
    for r, name in enumerate(names):
        e = np.asarray(errors[name])
        axp, axa = axes[r]
        axp.plot(t, e[:, 0] * 1e6, lw=0.9, label="e_x")
        axp.plot(t, e[:, 1] * 1e6, lw=0.9, label="e_y")
        axa.plot(t, e[:, 2] * 1e3, lw=0.9, color="C2", label="e_psi")
        axp.set_ylabel(f"{name}\n[um]")
        axa.set_ylabel("[mrad]")
        for ax in (axp, axa):
            ax.grid(True, lw=0.3)
            ax.legend(fontsize=7, loc="upper right")
    axes[-1][0].set_xlabel("t [s]")
    axes[-1][1].set_xlabel("t [s]")
    fig.suptitle(title or "direct kinematics: desired minus estimated pose")
    return save(fig, path)
