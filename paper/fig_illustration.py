"""An illustration in the style of the paper's Figure 1: a 2-D task with t_c = 45 s.

(a) state space and trajectory; (b) the reachability tube margin and the unsafe set's projection
in x2 (the obstacle's x2-range during the time every other dimension of the tube overlaps it);
(c) the STT adapted around it; (d) the STT in x1, where the obstacle appears only while the bent
x2 still overlaps it. The sets are ours (stt_sym/data/figure1.toml).
"""

from __future__ import annotations

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.patches import Rectangle

from paper.settings import Context
from stt_sym import builtin_spec_path, load_spec, simulate, synthesize
from stt_sym.study import plotting


def _windows(t, lower, upper, spec, j, i):
    """Time intervals during which every dimension but i of the tube overlaps obstacle j."""
    ulo, uhi = spec.obstacle_boxes[j]
    others = [k for k in range(spec.n) if k != i]
    mask = np.all([(lower[:, k] < uhi[k]) & (upper[:, k] > ulo[k]) for k in others], axis=0)
    edges = np.flatnonzero(np.diff(np.r_[0, mask.astype(int), 0]))
    return [(t[a], t[min(b, t.size - 1)]) for a, b in zip(edges[::2], edges[1::2])]


def _obstacle_in_time(ax, spec, t, lower, upper, i, label):
    """The obstacle as the tube's dimension i meets it: U_i during the other dimensions' overlap."""
    for j, (ulo, uhi) in enumerate(spec.obstacle_boxes):
        for a, b in _windows(t, lower, upper, spec, j, i):
            ax.add_patch(Rectangle((a, ulo[i]), b - a, uhi[i] - ulo[i], fc="tab:red", alpha=0.5, label=label))
            label = None


def make(ctx: Context) -> None:
    spec = load_spec(builtin_spec_path("figure1"))
    syn = synthesize(spec, kind="smooth", mode="guarded")
    result = simulate(spec, syn.controller)
    ts = np.linspace(0, spec.simulation.horizon * spec.t_c, 600 if ctx.fast else 2000)
    rho = np.array(syn.plan.rho(ts)).T
    w = np.array(syn.plan.width)

    fig, axes = plt.subplots(1, 4, figsize=(17, 4.2), constrained_layout=True)
    ax = axes[0]
    plotting.draw_sets(ax, spec)
    ax.plot(result.trajectory.x[:, 0], result.trajectory.x[:, 1], "k:", lw=1.6, label="trajectory")
    ax.legend(fontsize=8, loc="upper left")
    ax.set_title("(a) state space")
    for ax, title, i, adapted in (
        (axes[1], "(b) reachability tube in x2", 1, False),
        (axes[2], "(c) STT adapted in x2", 1, True),
        (axes[3], "(d) STT in x1", 0, True),
    ):
        if adapted:
            tr = result.trajectory
            ax.fill_between(
                tr.t, tr.gamma_l[:, i], tr.gamma_u[:, i], color="tab:cyan", alpha=0.4, label="STT"
            )
            ax.plot(tr.t, tr.x[:, i], "k:", lw=1.4, label=f"x{i + 1}(t)")
            _obstacle_in_time(ax, spec, tr.t, tr.gamma_l, tr.gamma_u, i, f"U projected on (t, x{i + 1})")
        else:
            ax.fill_between(
                ts,
                rho[:, i],
                rho[:, i] + w[i],
                color="tab:gray",
                alpha=0.35,
                label="[ρ, ρ + w] (no avoidance)",
            )
            _obstacle_in_time(ax, spec, ts, rho, rho + w, i, f"U projected on (t, x{i + 1})")
        ax.axhspan(spec.target.lo[i], spec.target.hi[i], color="tab:green", alpha=0.25, label="T")
        ax.axhspan(spec.initial.lo[i], spec.initial.hi[i], color="tab:blue", alpha=0.2, label="S")
        ax.axvline(spec.t_c, color="gray", ls="--", lw=0.8)
        ax.set_xlabel("t [s]")
        ax.set_ylabel(f"x{i + 1}")
        ax.set_title(title)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="upper left")
    fig.suptitle(f"STT design for a 2-D task: reach T from S within t_c = {spec.t_c:g} s, avoiding U")
    ctx.save(fig, "illustration_figure1_style")
