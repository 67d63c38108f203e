"""The figures of one run, drawn on axes: the plane (S, T, U, the path, the tube's boxes) and the
tube per dimension (γ_L, γ_U, x_i and the obstacles' bands against t).

The sim stage owns them so that a result draws itself (:meth:`SimulationResult.plot
<stt_sym.sim.simulate.SimulationResult.plot>`, :func:`plot_run`); :mod:`stt_sym.study.plotting`
draws the files of ``stt-sym run``, the demo and the studies with the same functions. A *result*
here is a :class:`~stt_sym.sim.simulate.SimulationResult` (its ``method`` and ``trajectory``),
which this module does not import (the result imports this module to draw itself). Nothing here
picks a matplotlib backend: pyplot is imported only by :func:`plot_run`, when a figure is made.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from matplotlib.patches import Circle, Rectangle

from stt_sym.task.options import SimOptions
from stt_sym.task.spec import Spec

__all__ = [
    "COLORS",
    "TUBE_COLORS",
    "draw_bands",
    "draw_dimension",
    "draw_dimensions",
    "draw_obstacle",
    "draw_plane",
    "draw_sets",
    "draw_trajectories",
    "draw_tube_boxes",
    "plot_run",
]

COLORS = ("tab:blue", "tab:orange", "tab:green", "tab:purple", "tab:brown", "tab:pink", "tab:gray")
#: Colours of the tube projections when several tubes are drawn on one plane.
TUBE_COLORS = ("tab:cyan", "tab:olive", "tab:red")


def _finite_box(lo, hi, limits):
    lo = [max(a, limits[i][0]) for i, a in enumerate(lo)]
    hi = [min(b, limits[i][1]) for i, b in enumerate(hi)]
    return lo, hi


def draw_sets(ax, spec: Spec, dims=(0, 1), *, obstacles: bool = True, options: SimOptions | None = None):
    """S, T and the obstacles of ``spec`` in the plane ``dims``; a moving obstacle also at four later
    times of the run (its horizon from ``options``, default the spec's)."""
    i, j = dims
    xs = [spec.initial.lo[i], spec.initial.hi[i], spec.target.lo[i], spec.target.hi[i]]
    ys = [spec.initial.lo[j], spec.initial.hi[j], spec.target.lo[j], spec.target.hi[j]]
    for lo, hi in spec.obstacle_boxes:  # what every obstacle covers over a run
        xs += [v for v in (lo[i], hi[i]) if np.isfinite(v)]
        ys += [v for v in (lo[j], hi[j]) if np.isfinite(v)]
    pad = 0.08 * max(max(xs) - min(xs), max(ys) - min(ys))
    limits = [(min(xs) - pad, max(xs) + pad), (min(ys) - pad, max(ys) + pad)]
    for box, color, label in ((spec.initial, "tab:blue", "S"), (spec.target, "tab:green", "T")):
        ax.add_patch(
            Rectangle(
                (box.lo[i], box.lo[j]),
                box.hi[i] - box.lo[i],
                box.hi[j] - box.lo[j],
                fc=color,
                ec=color,
                alpha=0.35,
                label=label,
                zorder=1,
            )
        )
    t_end = (options if options is not None else SimOptions.of(spec)).horizon * spec.t_c
    for k, u in enumerate(spec.unsafe if obstacles else ()):
        # A moving obstacle: faded at four later times of the run and along its path, solid at t = 0.
        for t in np.linspace(t_end, 0.0, 5) if u.moving else ():
            if t > 0:
                at = draw_obstacle(ax, u, float(t), (i, j), limits, alpha=0.15)
                ax.annotate(f"{t:.3g} s", at, ha="center", va="center", fontsize=6, color="darkred", zorder=5)
        centre = draw_obstacle(ax, u, 0.0, (i, j), limits, alpha=0.6)
        if u.moving:
            ts = np.unique(np.r_[np.linspace(0.0, t_end, 200), u.motion_times()])
            d = u.displacement(ts[(ts >= 0) & (ts <= t_end)])
            px = centre[0] + (d[:, i] if i < u.k else 0.0)
            py = centre[1] + (d[:, j] if j < u.k else 0.0)
            ax.plot(px, py, color="darkred", lw=0.8, ls=":", zorder=2)
        if k == 0:
            ax.add_patch(Rectangle((np.nan, np.nan), 0, 0, fc="tab:red", ec="darkred", alpha=0.6, label="U"))
        ax.annotate(f"U{k + 1}", centre, ha="center", va="center", fontsize=8, color="white", zorder=5)
    ax.set_xlim(*limits[0])
    ax.set_ylim(*limits[1])
    ax.set_aspect("equal")
    ax.set_xlabel(f"x{i + 1} [m]")
    ax.set_ylabel(f"x{j + 1} [m]")
    ax.grid(alpha=0.3)


def draw_obstacle(ax, u, t: float, dims, limits, *, alpha: float):
    """One obstacle at time t on the plane ``dims``: its box, or its disk where both are its own."""
    i, j = dims
    lo, hi = u.box_at(t)
    if u.shape == "disk" and i < u.k and j < u.k:
        c = np.array(u.center) + u.displacement(t)
        ax.add_patch(Circle((c[i], c[j]), u.radius, fc="tab:red", ec="darkred", alpha=alpha, zorder=1))
        return float(c[i]), float(c[j])
    blo, bhi = _finite_box((lo[i], lo[j]), (hi[i], hi[j]), limits)
    ax.add_patch(
        Rectangle(blo, bhi[0] - blo[0], bhi[1] - blo[1], fc="tab:red", ec="darkred", alpha=alpha, zorder=1)
    )
    return 0.5 * (blo[0] + bhi[0]), 0.5 * (blo[1] + bhi[1])


def draw_tube_boxes(ax, spec: Spec, result, *, n_boxes: int = 70, color="tab:cyan", label: str | None = None):
    """Projections of Γ(t) on the plane at ``n_boxes`` instants of [0, t_c]."""
    tr = result.trajectory
    if tr.gamma_l is None:
        return
    m = tr.t <= spec.t_c
    idx = np.linspace(0, np.flatnonzero(m)[-1], n_boxes).astype(int)
    for n, k in enumerate(idx):
        lo, up = tr.gamma_l[k], tr.gamma_u[k]
        ax.add_patch(
            Rectangle(
                (lo[0], lo[1]),
                up[0] - lo[0],
                up[1] - lo[1],
                fill=False,
                ec=color,
                lw=0.6,
                alpha=0.8,
                label=(label or f"tube Γ(t), {result.method}") if n == 0 else None,
                zorder=2,
            )
        )


def draw_trajectories(ax, results: Sequence):
    for k, r in enumerate(results):
        x = r.trajectory.x
        color = "black" if len(results) == 1 else COLORS[k % len(COLORS)]
        ax.plot(x[:, 0], x[:, 1], color=color, lw=1.4, label=r.method, zorder=4)
        ax.plot(x[0, 0], x[0, 1], "o", color=color, ms=4, zorder=4)


def draw_bands(ax, spec: Spec, i: int, ts_run):
    """The obstacles' extents in x_i over the times ``ts_run`` (bands; a moving one follows its
    motion) and the target's, on an axis of t against x_i."""
    ts_run = np.asarray(ts_run, dtype=float)
    for k, u in enumerate(spec.unsafe):  # each obstacle's extent in x_i over time: a band
        label = "obstacle projections" if k == 0 else None
        if u.moving:
            knots = u.motion_times()
            ts = np.unique(np.r_[ts_run, knots[(knots >= ts_run[0]) & (knots <= ts_run[-1])]])
            lo, hi = u.swept_box(ts, ts)
            if np.all(np.isfinite(lo[:, i])) and np.all(np.isfinite(hi[:, i])):
                ax.fill_between(ts, lo[:, i], hi[:, i], color="tab:red", alpha=0.18, lw=0, label=label)
            continue
        ulo, uhi = u.box_at(0.0)
        if np.isfinite(ulo[i]) and np.isfinite(uhi[i]):
            ax.axhspan(ulo[i], uhi[i], color="tab:red", alpha=0.12, label=label)
    ax.axhspan(spec.target.lo[i], spec.target.hi[i], color="tab:green", alpha=0.2, label="T")


def draw_dimension(ax, spec: Spec, result, i: int, *, legend: bool = True, state: bool = True):
    """γ_L,i, γ_U,i and x_i versus time (``state``), with the obstacles' and the target's projections."""
    tr = result.trajectory
    if tr.gamma_l is not None:
        ax.fill_between(
            tr.t, tr.gamma_l[:, i], tr.gamma_u[:, i], color="tab:cyan", alpha=0.35, label="tube [γ_L, γ_U]"
        )
        ax.plot(tr.t, tr.gamma_l[:, i], color="tab:blue", lw=0.8)
        ax.plot(tr.t, tr.gamma_u[:, i], color="tab:blue", lw=0.8)
    draw_bands(ax, spec, i, tr.t)
    if state:
        ax.plot(tr.t, tr.x[:, i], color="black", lw=1.2, label=f"x{i + 1}(t)")
    ax.axvline(spec.t_c, color="gray", ls="--", lw=0.8)
    ax.set_ylabel(f"x{i + 1}")
    ax.grid(alpha=0.3)
    if legend:
        ax.legend(loc="upper left", fontsize=7, ncol=2)


def draw_plane(
    ax,
    spec: Spec,
    results: Sequence,
    *,
    tube_of: int | Sequence[int] | None = 0,
    title: str | None = None,
    n_boxes: int = 70,
):
    """The plane (x1, x2) with S, T, U, every result's path and the projection of the tubes of the
    results ``tube_of`` (indices into ``results``; None: no tube).

    A task of one dimension has no plane: x1 is drawn against t there, with the first tube, the
    obstacles' and the target's extents (:func:`draw_dimension`) and every result's x1(t)."""
    which = [] if tube_of is None else [tube_of] if isinstance(tube_of, int) else list(tube_of)
    if spec.n < 2:
        draw_dimension(ax, spec, results[which[0] if which else 0], 0, legend=False, state=False)
        ax.plot(
            [0.0, 0.0], [spec.initial.lo[0], spec.initial.hi[0]], color="tab:blue", lw=5, alpha=0.5, label="S"
        )
        for k, r in enumerate(results):
            color = "black" if len(results) == 1 else COLORS[k % len(COLORS)]
            ax.plot(r.trajectory.t, r.trajectory.x[:, 0], color=color, lw=1.2, label=r.method, zorder=4)
        ax.set_xlabel("t [s]")
        ax.legend(loc="upper left", fontsize=8, framealpha=0.9)
        ax.set_title(title or f"{spec.name}: trajectories, t_c = {spec.t_c:g} s")
        return
    draw_sets(ax, spec)
    for m, k in enumerate(which):
        draw_tube_boxes(ax, spec, results[k], n_boxes=n_boxes, color=TUBE_COLORS[m % len(TUBE_COLORS)])
    draw_trajectories(ax, results)
    ax.legend(loc="upper left", fontsize=8, framealpha=0.9)
    ax.set_title(title or f"{spec.name}: trajectories, t_c = {spec.t_c:g} s")


def draw_dimensions(axes, spec: Spec, result, dims: Sequence[int]):
    """γ_L, γ_U and x_i versus time on ``axes``, one per dimension of ``dims`` (the legend on the
    first, the time label on the last)."""
    for k, (ax, i) in enumerate(zip(axes, dims)):
        draw_dimension(ax, spec, result, i, legend=k == 0)
    axes[0].set_title(f"{result.method}: tube and state per dimension (dashed: t_c)")
    axes[-1].set_xlabel("t [s]")


def plot_run(spec: Spec, result, *, dims: Sequence[int] | None = None):
    """One Figure of a run as ``stt-sym run`` draws it: the plane (:func:`draw_plane`, its tube's
    boxes) on the left and the tube per dimension (:func:`draw_dimensions`) on the right, one
    panel per dimension of ``dims`` (default: all), sharing the time axis.

    A task of one dimension has no plane (x1 against t is its dimension panel): one panel then."""
    import matplotlib.pyplot as plt

    dims = list(range(spec.n)) if dims is None else list(dims)
    if spec.n < 2:
        fig, ax = plt.subplots(figsize=(8, 4.2), layout="constrained")
        draw_plane(ax, spec, [result])
        return fig
    rows = max(1, len(dims))
    fig = plt.figure(figsize=(13, max(5.2, 2.3 * rows)), layout="constrained")
    grid = fig.add_gridspec(rows, 2, width_ratios=(1.15, 1.0))
    plane = fig.add_subplot(grid[:, 0])
    draw_plane(plane, spec, [result])
    if dims:
        first = fig.add_subplot(grid[0, 1])
        axes = [first] + [fig.add_subplot(grid[k, 1], sharex=first) for k in range(1, rows)]
        for ax in axes[:-1]:
            ax.tick_params(labelbottom=False)
        draw_dimensions(axes, spec, result, dims)
    return fig
