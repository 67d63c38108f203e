"""Figures a control engineer expects: the plane, the tube per dimension, the input norm.

All functions take results and return a matplotlib Figure (Agg backend, no display needed). The
drawing of one run on axes (the plane, the tube per dimension) is :mod:`stt_sym.sim.figures`,
which a result's own ``plot()`` uses too; its names are re-exported here.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.animation import FuncAnimation, PillowWriter
from matplotlib.patches import Rectangle

from stt_sym.sim.figures import (
    COLORS,
    TUBE_COLORS,
    draw_bands,
    draw_dimension,
    draw_dimensions,
    draw_obstacle,
    draw_plane,
    draw_sets,
    draw_trajectories,
    draw_tube_boxes,
)
from stt_sym.sim.simulate import SimulationResult
from stt_sym.study.engine import wilson_interval
from stt_sym.task.spec import Spec

__all__ = [
    "COLORS",
    "TUBE_COLORS",
    "draw_bands",
    "draw_dimension",
    "draw_dimensions",
    "draw_input_norms",
    "draw_obstacle",
    "draw_plane",
    "draw_sets",
    "draw_trajectories",
    "draw_tube_boxes",
    "plot_dimensions",
    "plot_effort_distribution",
    "plot_input_norms",
    "plot_matrix",
    "plot_plane",
    "render",
    "save",
    "write_study_figures",
]


def animate_run(
    spec: Spec, result: SimulationResult, path, *, dims=(0, 1), frames: int = 80, fps: int = 15, robot=None
):
    """An animated GIF of a run on the plane ``dims``: the robot, its tube box and the obstacles
    where they are at each frame's time (matplotlib's Pillow writer); x1 against t for a task of
    one dimension. With a unicycle ``robot`` (:mod:`stt_sym.task.robots`) the robot is drawn as
    an oriented disk of its body radius (its heading the state's third entry) and the tube box is
    its look-ahead point's."""
    tr = result.trajectory
    i, j = dims
    fig, ax = plt.subplots(figsize=(5.5, 5.0))
    idx = np.unique(np.linspace(0, tr.t.size - 1, frames).astype(int))

    if spec.n < 2:  # one dimension: x1 against t, drawn once; each frame moves the run's artists
        draw_bands(ax, spec, 0, tr.t)
        ax.set_xlim(float(tr.t[0]), float(tr.t[-1]))
        ax.set_xlabel("t [s]")
        ax.set_ylabel("x1")
        (tube_bar,) = ax.plot([], [], color="tab:cyan", lw=4, alpha=0.8)
        (trail,) = ax.plot([], [], color="black", lw=1.0)
        (dot,) = ax.plot([], [], "o", color="black", ms=4)

    def draw_line(k):
        t = float(tr.t[k])
        if tr.gamma_l is not None and np.all(np.isfinite(tr.gamma_l[k])):
            tube_bar.set_data([t, t], [tr.gamma_l[k, 0], tr.gamma_u[k, 0]])
        trail.set_data(tr.t[: k + 1], tr.x[: k + 1, 0])
        dot.set_data([t], [tr.x[k, 0]])
        ax.set_title(f"{spec.name}: t = {t:.2f} s")

    def draw(k):
        ax.clear()
        draw_sets(ax, spec, dims, obstacles=False)
        t = float(tr.t[k])
        limits = (ax.get_xlim(), ax.get_ylim())
        for u in spec.unsafe:
            draw_obstacle(ax, u, t, dims, limits, alpha=0.6)
        if tr.gamma_l is not None and np.all(np.isfinite(tr.gamma_l[k])):
            lo, hi = tr.gamma_l[k], tr.gamma_u[k]
            ax.add_patch(
                Rectangle((lo[i], lo[j]), hi[i] - lo[i], hi[j] - lo[j], fc="none", ec="tab:cyan", lw=1.5)
            )
        ax.plot(tr.x[: k + 1, i], tr.x[: k + 1, j], color="black", lw=1.0)
        if robot is not None and tr.x.shape[1] >= 3:
            from matplotlib.patches import Circle

            r, th = max(robot.body_radius, 1e-3), float(tr.x[k, 2])
            ax.add_patch(Circle((tr.x[k, 0], tr.x[k, 1]), r, fc="tab:red", ec="black", alpha=0.6, lw=0.8))
            ax.plot(
                [tr.x[k, 0], tr.x[k, 0] + r * np.cos(th)],
                [tr.x[k, 1], tr.x[k, 1] + r * np.sin(th)],
                "k-",
                lw=1.5,
            )
            ax.set_aspect("equal")
        else:
            ax.plot([tr.x[k, i]], [tr.x[k, j]], "o", color="black", ms=4)
        ax.set_title(f"{spec.name}: t = {t:.2f} s")

    anim = FuncAnimation(fig, draw if spec.n >= 2 else draw_line, frames=idx, interval=1000 / fps)
    anim.save(str(path), writer=PillowWriter(fps=fps))
    plt.close(fig)


def draw_input_norms(ax, spec: Spec, results: Sequence[SimulationResult], *, log: bool = True):
    """‖u(t)‖ of every result on one axis."""
    for k, r in enumerate(results):
        un = np.linalg.norm(r.trajectory.u, axis=1)
        ax.plot(
            r.trajectory.t,
            un,
            color=COLORS[k % len(COLORS)],
            lw=1.0,
            label=f"{r.method} (∫‖u‖²dt = {r.metrics.effort_l2:.3g})",
        )
    ax.axvline(spec.t_c, color="gray", ls="--", lw=0.8)
    if log:
        ax.set_yscale("log")
        norms = [np.linalg.norm(r.trajectory.u, axis=1) for r in results]
        finite = [n[np.isfinite(n)] for n in norms]
        peak = max((float(n.max()) for n in finite if n.size), default=1.0)
        top = max(peak, 1e-12)
        ax.set_ylim(top * 1e-4, top * 3)  # the tail below is the exact decay to rest
    ax.set_xlabel("t [s]")
    ax.set_ylabel("‖u(t)‖")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)


def _margins(fig, *, left=0.8, right=0.2, top=0.4, bottom=0.55, gap=0.25) -> None:
    """Fixed margins in inches for the figures drawn once per run (plane, tube per dimension,
    input norm): their sizes and labels are fixed, and the constrained layout engine measured a
    third of their drawing time."""
    w, h = fig.get_size_inches()
    rows = len(fig.axes)
    fig.subplots_adjust(
        left=left / w, right=1 - right / w, top=1 - top / h, bottom=bottom / h, hspace=gap * rows / h
    )


def plot_plane(
    spec: Spec,
    results: Sequence[SimulationResult],
    *,
    tube_of: int | Sequence[int] | None = 0,
    title: str | None = None,
    n_boxes: int = 70,
):
    """Plane (x1, x2) with S, T, U, trajectories and the projection of one or several results' tubes
    (:func:`~stt_sym.sim.figures.draw_plane`; a task of one dimension: x1 against t)."""
    fig, ax = plt.subplots(figsize=(7, 5.2))
    _margins(fig)
    draw_plane(ax, spec, results, tube_of=tube_of, title=title, n_boxes=n_boxes)
    return fig


def plot_robot(spec: Spec, result: SimulationResult, robot, *, bodies: int = 12):
    """A robot run in its position plane: S, T and the obstacles as stated, the tube of its
    look-ahead point (boxes), the path of its position, its body disk and heading at ``bodies``
    times, and the look-ahead point's path."""
    from matplotlib.patches import Circle

    fig, ax = plt.subplots(figsize=(7, 5.2))
    _margins(fig)
    draw_sets(ax, spec)
    traj = result.trajectory
    x = traj.x
    idx = np.linspace(0, x.shape[0] - 1, 40).astype(int)
    for k in idx:
        lo, up = traj.gamma_l[k], traj.gamma_u[k]
        ax.add_patch(
            Rectangle((lo[0], lo[1]), up[0] - lo[0], up[1] - lo[1], fill=False, color="tab:cyan", lw=0.5)
        )
    ax.plot(x[:, 0], x[:, 1], color="k", lw=1.2, label="position")
    p = x[:, :2] + robot.offset * np.column_stack([np.cos(x[:, 2]), np.sin(x[:, 2])])
    ax.plot(
        p[:, 0],
        p[:, 1],
        color="tab:orange",
        lw=0.8,
        ls="--",
        label=f"look-ahead point (ℓ = {robot.offset:.3g} m)",
    )
    r = max(robot.body_radius, 1e-3)
    for k in np.linspace(0, x.shape[0] - 1, bodies).astype(int):
        ax.add_patch(Circle((x[k, 0], x[k, 1]), r, fill=False, color="tab:red", lw=0.8))
        ax.arrow(
            x[k, 0],
            x[k, 1],
            2 * r * np.cos(x[k, 2]),
            2 * r * np.sin(x[k, 2]),
            width=0.15 * r,
            color="tab:red",
        )
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(f"{spec.name}: {result.method}")
    ax.legend(loc="best", fontsize=7)
    return fig


def plot_second_order(spec: Spec, result: SimulationResult, robot, check):
    """A second-order robot's run: the position plane (S, T and the obstacles as stated, the tube of
    its output y = q + β q′ as boxes, the positions' and the output's paths; the first two
    positions), and per position q′ and u against time with their certified bounds and boxes."""
    k = robot.m
    traj = result.trajectory
    q, qd, u = traj.x[:, :k], traj.x[:, k:], traj.u
    fig, axes = plt.subplots(1, 3, figsize=(14, 4.6), gridspec_kw={"width_ratios": [1.3, 1, 1]})
    _margins(fig)
    ax = axes[0]
    if k >= 2:
        draw_sets(ax, spec)
        for i in np.linspace(0, q.shape[0] - 1, 40).astype(int):
            lo, up = traj.gamma_l[i], traj.gamma_u[i]
            ax.add_patch(
                Rectangle((lo[0], lo[1]), up[0] - lo[0], up[1] - lo[1], fill=False, color="tab:cyan", lw=0.5)
            )
        y = q + robot.beta * qd
        ax.plot(q[:, 0], q[:, 1], color="k", lw=1.2, label="position q")
        ax.plot(
            y[:, 0], y[:, 1], color="tab:orange", lw=0.8, ls="--", label=f"output y = q + {robot.beta:.3g} q′"
        )
        ax.set_aspect("equal")
        ax.set_xlabel("q1")
        ax.set_ylabel("q2")
        ax.legend(loc="best", fontsize=7)
    else:
        ax.plot(traj.t, q[:, 0], color="k")
        ax.fill_between(traj.t, traj.gamma_l[:, 0], traj.gamma_u[:, 0], color="tab:cyan", alpha=0.3)
        ax.set_xlabel("t [s]")
        ax.set_ylabel("q1")
    ax.set_title(f"{spec.name}: {result.method}", fontsize=8)
    for ax, data, bound, box, name in (
        (axes[1], qd, check.v_bound, robot.v_max, "q′"),
        (axes[2], u, check.u_bound, robot.u_max, "u"),
    ):
        for i in range(k):
            ax.plot(traj.t, data[:, i], lw=0.9, label=f"{name}{i + 1}")
        for i in range(k):
            ax.axhline(bound[i], color="tab:red", ls="--", lw=0.7)
            ax.axhline(-bound[i], color="tab:red", ls="--", lw=0.7)
        ax.axhline(max(box), color="k", lw=0.7)
        ax.axhline(-max(box), color="k", lw=0.7)
        ax.set_xlabel("t [s]")
        ax.set_title(f"{name}: certified bound (dashed), box (solid)", fontsize=8)
        ax.legend(loc="best", fontsize=7)
    return fig


def plot_dimensions(spec: Spec, result: SimulationResult, *, dims: Sequence[int] | None = None):
    """γ_L, γ_U and x_i versus time, one panel per dimension."""
    dims = list(range(spec.n)) if dims is None else list(dims)
    fig, axes = plt.subplots(len(dims), 1, figsize=(8, 2.3 * len(dims)), sharex=True)
    _margins(fig)
    draw_dimensions(np.atleast_1d(axes), spec, result, dims)
    return fig


def plot_input_norms(spec: Spec, results: Sequence[SimulationResult], *, log: bool = True):
    """‖u(t)‖ of every result on one axis."""
    fig, ax = plt.subplots(figsize=(8, 3.6))
    _margins(fig)
    draw_input_norms(ax, spec, results, log=log)
    ax.set_title("control input norm")
    return fig


def _render(job) -> list[str]:
    name, args, kwargs, stem = job
    return save(globals()[name](*args, **kwargs), stem)


def render(jobs, *, workers: int = 1, meanwhile=None) -> list[str]:
    """Draw and save figures: each job is (name of a ``plot_*`` function here, args, kwargs, path
    stem), on ``workers`` processes (figures are independent; the files are the same).
    ``meanwhile()``, if given, is called in this process while the workers draw."""
    jobs = list(jobs)
    if workers <= 1 or len(jobs) < 2:
        if meanwhile is not None:
            meanwhile()
        return [p for job in jobs for p in _render(job)]
    from concurrent.futures import ProcessPoolExecutor

    with ProcessPoolExecutor(max_workers=workers) as pool:
        drawn = pool.map(_render, jobs, chunksize=2)  # every job is submitted here
        if meanwhile is not None:
            meanwhile()
        return [p for paths in drawn for p in paths]


def save(fig, path_stem, *, formats=("png",)) -> list[str]:
    """Save in each of ``formats`` (and close); returns the paths written."""
    paths = []
    for fmt in formats:
        path = f"{path_stem}.{fmt}"
        fig.savefig(path, dpi=130)
        paths.append(path)
    plt.close(fig)
    return paths


def _success_text(k: int, n: int, lo: float, hi: float) -> str:
    return f"{k}/{n} [{100 * lo:.0f}, {100 * hi:.0f}] %"


def plot_effort_distribution(rows, *, colors: dict | None = None, title: str | None = None):
    """Effort per method over all runs of a study (box plot, log scale): ∫‖u‖²dt ÷ L*²/t_c where
    every run has its bound, else ∫‖u‖²dt; beside each box the method's success (the task) with
    its 95 % Wilson interval."""
    methods = list(dict.fromkeys(r.method for r in rows))
    colors = colors or {m: COLORS[k % len(COLORS)] for k, m in enumerate(methods)}
    use_ratio = all(r.effort_ratio is not None for r in rows)
    fig, ax = plt.subplots(figsize=(8, 0.7 * len(methods) + 1.8), constrained_layout=True)
    labels = []
    for k, m in enumerate(methods):
        rs = [r for r in rows if r.method == m]
        v = np.array([r.effort_ratio if use_ratio else r.effort_l2 for r in rs], dtype=float)
        v = v[np.isfinite(v) & (v > 0)]
        if v.size:
            bp = ax.boxplot(v, positions=[k], orientation="horizontal", widths=0.6, patch_artist=True)
            for patch in bp["boxes"]:
                patch.set(facecolor=colors[m], alpha=0.45)
        ok = sum(r.satisfied for r in rs)
        lo, hi = wilson_interval(ok, len(rs))
        labels.append(f"{rs[0].label}\ntask met {_success_text(ok, len(rs), lo, hi)}")
    ax.set_yticks(range(len(methods)), labels, fontsize=7)
    ax.set_ylim(-0.6, len(methods) - 0.4)
    ax.invert_yaxis()
    ax.set_xscale("log")
    ax.set_xlabel("∫‖u‖²dt ÷ L*²/t_c (per run)" if use_ratio else "∫‖u‖²dt (per run)")
    ax.set_title(
        title or f"effort per method over {len(rows)} runs (success: the task, 95 % Wilson interval)"
    )
    ax.grid(alpha=0.3, which="both", axis="x")
    return fig


def plot_matrix(cells: Sequence[dict], methods: Sequence[str], *, colors: dict | None = None):
    """Where each method wins: one square per scenario cell (rows: disturbance class; columns:
    control period × u_max × gain range), coloured by the cell's best method — highest success
    (the task), ties broken by the lower median effort ÷ L*²/t_c — and labelled with it and its
    success; grey when no method met the task in any run. ``cells``: the matrix's best-method
    records (:func:`stt_sym.study.matrix.best_per_cell`)."""
    colors = colors or {m: COLORS[k % len(COLORS)] for k, m in enumerate(methods)}
    kinds = list(dict.fromkeys(c["disturbance"] for c in cells))
    cols = list(dict.fromkeys((c["control_period_s"], c["u_max"], tuple(c["gain_scale"])) for c in cells))
    fig, ax = plt.subplots(figsize=(1.5 * len(cols) + 2.5, 0.75 * len(kinds) + 2.2), constrained_layout=True)
    for c in cells:
        i = kinds.index(c["disturbance"])
        j = cols.index((c["control_period_s"], c["u_max"], tuple(c["gain_scale"])))
        best = c["best"]
        face = colors.get(best, "lightgray") if best else "lightgray"
        ax.add_patch(Rectangle((j - 0.5, i - 0.5), 1, 1, fc=face, ec="white", lw=2, alpha=0.8))
        text = "none met\nthe task" if not best else f"{best}\n{100 * c['success_rate']:.0f} %"
        ax.text(j, i, text, ha="center", va="center", fontsize=7)
    ax.set_xlim(-0.5, len(cols) - 0.5)
    ax.set_ylim(len(kinds) - 0.5, -0.5)
    ax.set_yticks(range(len(kinds)), kinds)
    gain = lambda g: "nominal" if tuple(g) == (1.0, 1.0) else f"g×[{g[0]:g}, {g[1]:g}]"  # noqa: E731
    ax.set_xticks(
        range(len(cols)),
        [f"{1 / h:g} Hz\nu_max={um:g}\n{gain(g)}" for h, um, g in cols],
        fontsize=7,
    )
    for m in methods:
        ax.add_patch(Rectangle((np.nan, np.nan), 0, 0, fc=colors[m], label=m))
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1), fontsize=7)
    ax.set_title("best method per cell: success (the task), then effort ÷ L*²/t_c")
    return fig


def _sweep_points(rows) -> int:
    return len(
        {(r.control_period_s, r.bound, r.u_max, r.disturbance.get("kind"), r.gain_scale) for r in rows}
    )


def write_study_figures(study, spec: Spec | None, folder) -> list[Path]:
    """Trajectories (first seed and sweep point); the effort distribution per method with its
    success (every study); where the study has more than one sweep point, success vs w̄ per
    control period with Wilson intervals (one panel per u_max) and effort ÷ L*²/t_c against
    success (Pareto); compute per decision.

    ``study`` is a :class:`~stt_sym.study.engine.StudyResult`."""
    folder = Path(folder)
    summary = study.summary()
    rows = study.rows
    methods = list(dict.fromkeys(r.method for r in rows))
    color = {m: COLORS[k % len(COLORS)] for k, m in enumerate(methods)}
    periods = sorted({r.control_period_s for r in rows})
    marker = {h: "osD^v<>"[k % 7] for k, h in enumerate(periods)}
    style = {h: ("-", "--", "-.", ":")[k % 4] for k, h in enumerate(periods)}
    written = []

    fig, ax = plt.subplots(figsize=(7, 5.2), constrained_layout=True)
    r0 = rows[0]
    first = [(r, xy) for r, xy in zip(rows, study.xy) if r.case == r0.case and r.seed == r0.seed and xy]
    if spec is not None and spec.n >= 2:
        draw_sets(ax, spec)
    elif spec is not None:  # one dimension: the points are (t, x1) (engine.plane_points)
        ends = [p[0] for _, xy in first for p in (xy[0], xy[-1])] or [0.0, spec.t_c]
        draw_bands(ax, spec, 0, np.linspace(min(ends), max(ends), 200))
        ax.axvline(spec.t_c, color="gray", ls="--", lw=0.8)
        ax.set_xlabel("t [s]")
        ax.set_ylabel("x1")
    for k, (r, xy) in enumerate(first):
        xy = np.array(xy)
        ax.plot(
            xy[:, 0], xy[:, 1], color=color[r.method], lw=1.3, label=r.label, ls=("-", "--", "-.", ":")[k % 4]
        )
    ax.legend(fontsize=8, loc="upper left")
    ax.set_title(f"trajectories of every method (seed {r0.seed}, {r0.case})")
    save(fig, folder / "trajectories")
    written.append(folder / "trajectories.png")

    save(plot_effort_distribution(rows, colors=color), folder / "effort_distribution")
    written.append(folder / "effort_distribution.png")
    if _sweep_points(rows) > 1:
        written += _sweep_figures(summary, methods, color, periods, marker, style, folder)
    written += _compute_figure(rows, methods, periods, folder)
    return written


def _sweep_figures(summary, methods, color, periods, marker, style, folder: Path) -> list[Path]:
    """success_vs_bound.png and pareto.png (studies with more than one sweep point)."""
    written = []
    u_maxes = sorted({s["u_max"] for s in summary})
    fig, axes = plt.subplots(
        1, len(u_maxes), figsize=(5.5 * len(u_maxes), 4.2), squeeze=False, constrained_layout=True
    )
    for ax, um in zip(axes[0], u_maxes):
        for m in methods:
            for h in periods:
                pts = sorted(
                    (s["bound"], s["success_rate"], s["wilson_lo"], s["wilson_hi"])
                    for s in summary
                    if s["method"] == m and s["control_period_s"] == h and s["u_max"] == um
                )
                if not pts:
                    continue
                b, p, lo, hi = map(np.array, zip(*pts))
                period = "continuous" if h == 0 else f"h={h:g} s"
                ax.errorbar(
                    b,
                    p,
                    yerr=[p - lo, hi - p],
                    color=color[m],
                    ls=style[h],
                    marker=marker[h],
                    capsize=3,
                    lw=1.1,
                    ms=4,
                    label=f"{m} ({period})",
                    clip_on=False,
                )
        ax.set_xlabel("disturbance bound w̄ = ‖w‖∞")
        ax.set_ylabel("success rate: the task (95 % Wilson interval)")
        ax.set_ylim(0.0, 1.0)  # a rate: the axis never leaves [0, 1]
        ax.set_title(f"u_max = {um:g}")
        ax.grid(alpha=0.3)
    axes[0][-1].legend(fontsize=7, loc="best")
    save(fig, folder / "success_vs_bound")
    written.append(folder / "success_vs_bound.png")

    fig, ax = plt.subplots(figsize=(7, 4.8), constrained_layout=True)
    use_ratio = any(s["effort_ratio_median"] is not None for s in summary)
    key = "effort_ratio_median" if use_ratio else "effort_median"
    for s in summary:
        y = s[key]
        if y is None or not np.isfinite(y):
            continue
        ax.scatter(s["success_rate"], y, color=color[s["method"]], marker=marker[s["control_period_s"]], s=30)
    for m in methods:
        ax.scatter([], [], color=color[m], label=m)
    ax.set_yscale("log")
    ax.set_xlim(0.0, 1.0)
    ax.set_xlabel("success rate (the task)")
    ax.set_ylabel("median ∫‖u‖²dt ÷ L*²/t_c" if use_ratio else "median ∫‖u‖²dt")
    ax.set_title("effort against success, one point per method and sweep point")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    save(fig, folder / "pareto")
    written.append(folder / "pareto.png")
    return written


def _compute_figure(rows, methods, periods, folder: Path) -> list[Path]:
    """compute_per_decision.png: the median compute per decision of every run, per method and period."""
    written = []
    fig, ax = plt.subplots(figsize=(max(6, 1.2 * len(methods) * len(periods)), 4.2), constrained_layout=True)
    data, labels = [], []
    for m in methods:
        for h in periods:
            v = [r.decision_time_median_us for r in rows if r.method == m and r.control_period_s == h]
            v = [x for x in v if x is not None and np.isfinite(x) and x > 0]
            if v:
                data.append(v)
                labels.append(f"{m}\n{'continuous' if h == 0 else f'h={h:g}'}")
    if data:
        ax.boxplot(data, tick_labels=labels)
    ax.set_yscale("log")
    ax.set_ylabel("compute per decision [µs] (median per run)")
    ax.set_title("compute per decision (MPC: per NLP solve; CBF-QP: per QP; STT: per law evaluation)")
    ax.tick_params(axis="x", labelsize=7)
    ax.grid(alpha=0.3, which="both")
    save(fig, folder / "compute_per_decision")
    written.append(folder / "compute_per_decision.png")
    return written
