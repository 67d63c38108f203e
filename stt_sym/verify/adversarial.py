"""Adversarial tasks for the certifier: thin, near-touching, round and moving obstacles, v ≪ δt ≪ Δ ≪ t_c.

Used by the certifier's property test and by ``python -m stt_sym.bench.certify``; each case is a
valid :class:`~stt_sym.task.spec.Spec` built from a seed, so every outcome can be reproduced.
"""

from __future__ import annotations

import numpy as np

from stt_sym.task.obstacles import Obstacle
from stt_sym.task.spec import TUBE_KINDS, Box, ControllerSettings, Spec, SystemSettings, TubeSettings

__all__ = ["adversarial_spec", "dense_check"]


def adversarial_spec(seed: int) -> Spec:
    """A 2-D integrator task with one to three obstacles and extreme tube time scales."""
    rng = np.random.default_rng(seed)
    t_c = float(10 ** rng.uniform(1.0, 5.0))
    v = float(10 ** rng.uniform(-4.0, -1.0)) * (1.0 if rng.uniform() < 0.5 else t_c / 100)
    delta_t = v * float(10 ** rng.uniform(0.3, 2.0))
    delta = delta_t * float(10 ** rng.uniform(0.3, 2.0))
    delta = min(delta, 0.2 * t_c)
    delta_t = min(delta_t, 0.5 * delta)
    v = min(v, 0.5 * delta_t)
    initial = Box((0.0, 0.0), (1.0, 1.0), name="initial")
    target = Box((9.0, 9.0), (10.0, 10.0), name="target")
    unsafe: list[Box | Obstacle] = []

    def add(lo, hi):
        box = Box(tuple(lo), tuple(hi), name=f"U{len(unsafe) + 1}")
        if not (box.intersects(initial) or box.intersects(target)):
            unsafe.append(box)

    # A block across the straight route, so the tube must bend ...
    c = float(rng.uniform(3.0, 7.0))
    half = rng.uniform(0.3, 1.5, size=2)
    add((c - half[0], c - half[1]), (c + half[0], c + half[1]))
    # ... a thin plate near one of its corners, so the bend can sweep through it ...
    corner = np.array([c, c]) + half * rng.choice([-1.0, 1.0], size=2)
    thick = float(10 ** rng.uniform(-3.0, -1.0))
    long = float(rng.uniform(0.2, 2.0))
    offset = corner + rng.uniform(0.02, 0.6, size=2) * rng.choice([-1.0, 1.0], size=2)
    w, h = (thick, long) if rng.uniform() < 0.5 else (long, thick)
    add(offset - np.array([w, h]) / 2, offset + np.array([w, h]) / 2)
    # ... and sometimes one more anywhere: a box, a disk, or either moving across the route.
    if rng.uniform() < 0.5:
        cx, cy = rng.uniform(2.0, 8.0, size=2)
        w, h = rng.uniform(0.001, 1.0, size=2)
        shape = "disk" if rng.uniform() < 0.4 else "box"
        velocity = tuple(rng.uniform(-1.0, 1.0, size=2) * 8.0 / t_c) if rng.uniform() < 0.4 else None
        if shape == "box" and velocity is None:
            add((cx - w, cy - h), (cx + w, cy + h))
        else:
            extra = {"velocity": velocity} if velocity is not None else {}
            if shape == "disk":
                ob = Obstacle("disk", center=(cx, cy), radius=float(max(w, 0.01)), **extra)
            else:
                ob = Obstacle("box", (cx - w, cy - h), (cx + w, cy + h), **extra)
            if not (ob.meets_box(initial.lo, initial.hi, 0.0) or ob.meets_box(target.lo, target.hi, t_c)):
                unsafe.append(ob)
    tube = TubeSettings(delta=delta, delta_t=delta_t, v=v, d_u=float(rng.uniform(0.01, 0.1)))
    return Spec(
        t_c=t_c,
        initial=initial,
        target=target,
        unsafe=tuple(unsafe),
        system=SystemSettings(model="integrator"),
        tube=tube,
        controller=ControllerSettings(),
        name=f"adversarial-{seed}",
    )


def dense_check(tube, points: int = 1_000_000) -> dict:
    """The tube sampled at ``points`` uniform times plus 20 000 around each feature time.

    Returns the smallest obstacle gap, the Γ(t_c) ⊂ T margin and the smallest width found.
    """

    spec = tube.plan.spec
    t_c = spec.t_c
    o = tube.plan.options
    scale = min(o.v, o.delta_t)
    local = [
        np.clip(f + np.linspace(-200 * scale, 200 * scale, 20_000), 0.0, t_c) for f in tube.feature_times()
    ]
    ts = np.unique(np.concatenate([np.linspace(0.0, t_c, points), *local]))
    zs = tube.integrate_z(ts)
    f = tube.bounds.map(ts.size)
    lo, up = (np.asarray(a.full()).T for a in f(ts[None, :], zs.T))
    gap = np.inf
    t_end = max(tube.plan.t_end, t_c)
    stay = np.linspace(t_c, t_end, max(points // 10, 2))  # after t_c the tube is Γ(t_c)
    for u in spec.unsafe:
        gap = min(gap, float(u.separation(lo, up, ts, ts).min()))
        if u.moving:
            n_stay = stay.size
            sep = u.separation(np.tile(lo[-1], (n_stay, 1)), np.tile(up[-1], (n_stay, 1)), stay, stay)
            gap = min(gap, float(sep.min()))
    end = np.minimum(lo[-1] - spec.target.lo_array, spec.target.hi_array - up[-1]).min()
    return {"gap": gap, "target_margin": float(end), "width": float((up - lo).min()), "points": ts.size}


KINDS = tuple(k for k in TUBE_KINDS)
