"""Paper Figure 'control': control effort of the smooth tube against the circumvent tube."""

from __future__ import annotations

import matplotlib.pyplot as plt
import numpy as np
from scipy.integrate import cumulative_trapezoid

from paper.runs import stt_runs
from paper.settings import Context


def make(ctx: Context) -> None:
    fig, axes = plt.subplots(2, 2, figsize=(12, 6), sharex=True, constrained_layout=True)
    for col, case in enumerate(("nominal", "disturbed")):
        runs = stt_runs(ctx, case)
        pair = [runs["smooth (guarded)"][1], runs["circumvent"][1]]
        for r, color in zip(pair, ("tab:blue", "tab:red")):
            tr = r.trajectory
            un = np.linalg.norm(tr.u, axis=1)
            axes[0, col].plot(tr.t, un, color=color, lw=1.0, label=r.method)
            axes[1, col].plot(
                tr.t,
                cumulative_trapezoid(un**2, tr.t, initial=0.0),
                color=color,
                lw=1.2,
                label=f"{r.method}: ∫‖u‖²dt = {r.metrics.effort_l2:.1f}",
            )
        ratio = pair[1].metrics.effort_l2 / pair[0].metrics.effort_l2
        title = "nominal" if case == "nominal" else "disturbed, ‖w‖∞ ≤ 1 m/s"
        axes[0, col].set_title(f"{title}: circumvent needs {ratio:.1f}× the effort")
        axes[0, col].set_ylabel("‖u(t)‖")
        axes[1, col].set_ylabel("∫₀ᵗ ‖u‖² dτ")
        axes[1, col].set_xlabel("t [s]")
        spec = ctx.case
        for a in axes[:, col]:
            a.axvline(spec.t_c, color="gray", ls="--", lw=0.8)
            a.grid(alpha=0.3)
            a.legend(fontsize=8, loc="upper left")
    ctx.save(fig, "control_effort_smooth_vs_circumvent")
