"""Paper Figure 'main_t': the case-study trajectory with the STT, on the plane and in x1, x2."""

from __future__ import annotations

import matplotlib.pyplot as plt

from paper.runs import stt_runs
from paper.settings import Context
from stt_sym.study import plotting


def make(ctx: Context) -> None:
    runs = stt_runs(ctx)
    _method, result = runs["smooth (guarded)"]
    spec = ctx.case
    fig = plt.figure(figsize=(12, 5.2), constrained_layout=True)
    grid = fig.add_gridspec(2, 2, width_ratios=[1.25, 1])
    ax = fig.add_subplot(grid[:, 0])
    plotting.draw_sets(ax, spec)
    boxes = 60 if ctx.fast else 90
    plotting.draw_tube_boxes(ax, spec, result, n_boxes=boxes, label="STT Γ(t), smooth (guarded)")
    drawn = [result]
    if "optimal" in runs:  # the minimum-effort tube beside it
        opt = runs["optimal"][1]
        plotting.draw_tube_boxes(ax, spec, opt, n_boxes=boxes, color="tab:olive", label="STT Γ(t), optimal")
        drawn.append(opt)
    plotting.draw_trajectories(ax, drawn)
    ax.legend(loc="upper left", fontsize=8, framealpha=0.9)
    ax.set_title(f"trajectories and STTs (projections), t_c = {spec.t_c:g} s")
    for row, i in enumerate((0, 1)):
        a = fig.add_subplot(grid[row, 1])
        plotting.draw_dimension(a, spec, result, i, legend=row == 0)
        a.set_ylabel(f"x{i + 1} [m]")
        if row == 1:
            a.set_xlabel("t [s]")
    ctx.save(fig, "case_study_trajectory_and_tubes")
