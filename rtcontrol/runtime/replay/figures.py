"""PNG figures in the manner of the paper's Figures 8-10, plus torques and lateness, from a stream.

Time series are decimated as they arrive: every `step`-th cycle is kept, and when more than
`MAX_POINTS` are kept, every second one is dropped and the step doubles, so at most MAX_POINTS
cycles are held whatever the log's length (all of them up to that length); matplotlib's own
memory grows with the points drawn, so the cap also bounds it (~270 MB peak with the figures). The lateness
histogram counts every cycle (through a `QuantileSketch`). matplotlib is imported only when
figures are drawn: it is an optional dependency of a headless service.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from rtcontrol.runtime.record import RECORD_DTYPE
from rtcontrol.runtime.replay.mcap_chunks import LogError
from rtcontrol.runtime.replay.reader import Batch, LogSource
from rtcontrol.runtime.replay.sketch import QuantileSketch

MAX_POINTS = 50_000        # per series: far more than a figure has pixels across
_FIELDS = ("t_ns", "x_ref", "x_est", "x_true", "tau_cmd", "tau_actual", "residual_n", "dk_error")
_KEPT = np.dtype([(f, RECORD_DTYPE.fields[f][0]) for f in _FIELDS] + [("truth", "?")])  # type: ignore[index]


class Decimated:
    """The cycles kept for the figures and the lateness of all of them."""

    def __init__(self, max_points: int = MAX_POINTS) -> None:
        self.max_points = max_points
        self.step = 1
        self.seen = 0
        self.parts: list[np.ndarray] = []
        self.kept = 0
        self.t0: int | None = None
        self.lateness = QuantileSketch()

    def add(self, b: Batch, snapshot: np.ndarray | None = None) -> None:
        r = b.records
        if len(r) == 0:
            return
        if self.t0 is None:
            self.t0 = int(r["t_ns"][0])
        self.lateness.add(r["lateness_ns"])
        off = (-self.seen) % self.step
        self.seen += len(r)
        sel = r[off::self.step]
        part = np.empty(len(sel), _KEPT)
        for f in _FIELDS:
            part[f] = sel[f]
        part["truth"] = b.truth[off::self.step]
        self.parts.append(part)
        self.kept += len(part)
        while self.kept > self.max_points:
            # the kept cycles are the multiples of step: every second one is a multiple of 2 step
            allp = np.concatenate(self.parts)[::2]
            self.parts = [allp]
            self.kept = len(allp)
            self.step *= 2

    def series(self) -> np.ndarray:
        return np.concatenate(self.parts) if self.parts else np.zeros(0, _KEPT)


def plot(log: LogSource, outdir: str | Path) -> list[Path]:
    """Figures of a source (read through once)."""
    d = Decimated()
    for b in log.batches():
        d.add(b)
    return draw(d, outdir)


def draw(d: Decimated, outdir: str | Path) -> list[Path]:
    rs = d.series()
    if len(rs) == 0 or d.t0 is None:
        raise LogError("no complete cycles to plot")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(outdir)
    out.mkdir(parents=True, exist_ok=True)
    t = (rs["t_ns"].astype(np.int64) - d.t0) / 1e9
    files: list[Path] = []
    labels = ("x [mm]", "y [mm]", "psi [mrad]")

    fig, axes = plt.subplots(3, 1, sharex=True, figsize=(9, 7))
    e = (rs["x_ref"] - rs["x_est"]) * 1000.0
    truth = rs["truth"]
    for k, ax in enumerate(axes):
        ax.plot(t, e[:, k], lw=0.8, label="x_d - x (estimate)")
        if truth.any():
            et = (rs["x_ref"] - rs["x_true"]) * 1000.0
            ee = (rs["x_est"] - rs["x_true"]) * 1000.0
            ax.plot(t[truth], et[truth, k], lw=0.8, label="x_d - x_true")
            ax.plot(t[truth], ee[truth, k], lw=0.8, label="x (estimate) - x_true")
        ax.set_ylabel(labels[k])
        ax.grid(True, alpha=0.3)
    axes[0].legend(loc="upper right", fontsize=8)
    axes[0].set_title("Time history of differences")
    axes[-1].set_xlabel("t [s]")
    fig.tight_layout()
    files.append(out / "errors.png")
    fig.savefig(files[-1], dpi=120)
    plt.close(fig)

    fig = plt.figure(figsize=(11, 6))
    ax = fig.add_subplot(1, 2, 1)
    ax.plot(rs["x_ref"][:, 0], rs["x_ref"][:, 1], "-", lw=1.2, label="desired")
    ax.plot(rs["x_est"][:, 0], rs["x_est"][:, 1], ":", lw=1.5, label="computed (estimate)")
    if truth.any():
        ax.plot(rs["x_true"][truth, 0], rs["x_true"][truth, 1], "--", lw=0.8, label="true")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title("Desired (solid) and computed (dotted) path")
    for k, name in enumerate(("x [m]", "y [m]", "psi [rad]")):
        a = fig.add_subplot(3, 2, 2 * k + 2)
        a.plot(t, rs["x_ref"][:, k], "-", lw=1.0)
        a.plot(t, rs["x_est"][:, k], ":", lw=1.3)
        a.set_ylabel(name)
        a.grid(True, alpha=0.3)
    fig.tight_layout()
    files.append(out / "path.png")
    fig.savefig(files[-1], dpi=120)
    plt.close(fig)

    fig, axes = plt.subplots(4, 1, sharex=True, figsize=(9, 8))
    for k, ax in enumerate(axes):
        ax.plot(t, rs["tau_cmd"][:, k], lw=0.8, label="commanded")
        ax.plot(t, rs["tau_actual"][:, k], lw=0.6, alpha=0.8, label="actual (drive)")
        ax.set_ylabel(f"tau{k + 1} [N m]")
        ax.grid(True, alpha=0.3)
    axes[0].legend(loc="upper right", fontsize=8)
    axes[0].set_title("Drive torques (joint side)")
    axes[-1].set_xlabel("t [s]")
    fig.tight_layout()
    files.append(out / "torques.png")
    fig.savefig(files[-1], dpi=120)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(8, 4.5))
    vals, counts = d.lateness.bins()
    ax.hist(vals / 1e3, bins=200, weights=counts, log=True)
    p99 = d.lateness.percentiles([99], scale=1e3)[0]
    ax.axvline(p99, color="r", lw=0.8, label=f"p99 {p99:.1f} us")
    ax.set_xlabel("wake lateness [us]")
    ax.set_ylabel("cycles")
    ax.legend()
    ax.set_title("Loop wake-up lateness")
    fig.tight_layout()
    files.append(out / "lateness.png")
    fig.savefig(files[-1], dpi=120)
    plt.close(fig)

    fig, axes = plt.subplots(2, 1, sharex=True, figsize=(9, 5))
    axes[0].plot(t, rs["residual_n"], lw=0.8)
    axes[0].set_ylabel("4th-encoder residual [counts]")
    axes[1].plot(t, rs["dk_error"], lw=0.8)
    axes[1].set_ylabel("DK error [rad]")
    axes[1].set_xlabel("t [s]")
    for a in axes:
        a.grid(True, alpha=0.3)
    fig.tight_layout()
    files.append(out / "dk.png")
    fig.savefig(files[-1], dpi=120)
    plt.close(fig)
    return files
