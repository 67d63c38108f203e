"""The paper's dimension rule against the safe rule on the paper's own case study.

The tube built with the paper's rule (x1 for U1 and for the wall U3) is drawn with its
intersections; the safe rule's tube (x2) keeps clear. Both closed-form, same Δ, d_U.
"""

from __future__ import annotations

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.patches import Rectangle

from paper.settings import Context
from stt_sym import build_tube, certify, plan_for
from stt_sym.study import plotting
from stt_sym.task.geometry import signed_gap


def _draw(ax, spec, tube, color, label, n):
    s = tube.sample(np.linspace(0, spec.t_c, n))
    gaps = np.min([signed_gap(s.lower, s.upper, lo, hi) for lo, hi in spec.obstacle_boxes], axis=0)
    for k in range(0, s.t.size, max(1, s.t.size // 80)):
        bad = gaps[k] <= 0
        ax.add_patch(
            Rectangle(
                (s.lower[k, 0], s.lower[k, 1]),
                *(s.upper[k, :2] - s.lower[k, :2]),
                fill=bad,
                fc="black" if bad else "none",
                ec="black" if bad else color,
                lw=0.6,
                alpha=0.7,
                label=label if k == 0 else None,
                zorder=3,
            )
        )


def make(ctx: Context) -> None:
    spec = ctx.case
    fig, axes = plt.subplots(1, 2, figsize=(13, 5), constrained_layout=True)
    for ax, rule, color in zip(axes, ("paper", "safe"), ("tab:orange", "tab:cyan")):
        plan = plan_for(spec, rule=rule)
        tube = build_tube(plan, "closed-form")
        cert = certify(tube)
        plotting.draw_sets(ax, spec)
        _draw(ax, spec, tube, color, f"Γ(t), {rule} rule (black: intersects U)", 2001)
        dims = ", ".join(f"U{j + 1}→x{d.dim + 1}" for d in plan.detours for j in d.obstacles)
        hit = cert.extras.get("intersected", {})
        verdict = (
            ("intersects " + ", ".join(f"{k} by {-m:.2f} m" for k, (m, _t) in hit.items()))
            if hit
            else f"certified, clearance {cert.condition('(iii)').margin:.2f} m"
        )
        ax.set_title(f"{rule} dimension rule ({dims}):\n{verdict}", fontsize=10)
        ax.legend(loc="upper left", fontsize=8)
    ctx.save(fig, "dimension_rule_paper_vs_safe")
