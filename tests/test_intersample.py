"""Run metrics between samples: a crossing between two output samples is caught."""

from __future__ import annotations

import numpy as np

from stt_sym import simulate
from stt_sym.task.spec import spec_from_dict


def _wall_task(thickness: float):
    return spec_from_dict(
        {
            "t_c": 10.0,
            "initial": {"lo": [0.0, 0.0], "hi": [1.0, 1.0]},
            "target": {"lo": [9.0, 0.0], "hi": [10.0, 1.0]},
            "unsafe": [{"lo": [4.2, -5.0], "hi": [4.2 + thickness, 5.0]}],
            "system": {"model": "integrator"},
        }
    )


def straight_ahead(t, x):
    return np.array([1.0, 0.0])


def test_a_crossing_between_two_samples_is_a_collision():
    # 1 m/s through a 1 cm wall with samples every 0.5 s: no sample is inside it.
    spec = _wall_task(0.01)
    res = simulate(spec, straight_ahead, dt=0.5, t_end=10.0)
    samples_clear = np.all((res.trajectory.x[:, 0] < 4.2) | (res.trajectory.x[:, 0] > 4.21))
    assert samples_clear  # the samples alone would call this run collision-free
    assert res.metrics.collided and not res.satisfied
    assert res.metrics.min_clearance <= 0
    assert res.metrics.between_samples == "violated"


def test_a_clear_run_is_proven_between_samples():
    spec = _wall_task(0.01)

    def stop_short(t, x):
        return np.array([1.0 if x[0] < 3.5 else 0.0, 0.0])

    res = simulate(spec, stop_short, dt=0.5, t_end=10.0)
    assert not res.metrics.collided and res.metrics.between_samples == "proven"
    assert res.metrics.min_clearance > 0.5


def test_stt_runs_are_proven_inside_the_tube(paper_spec, safe_plan):
    from stt_sym import synthesize

    syn = synthesize(paper_spec, kind="closed-form", plan=safe_plan)
    res = simulate(paper_spec, syn.controller, sampled=True, dt=0.01)
    assert res.satisfied and res.metrics.between_samples == "proven"
    assert res.metrics.max_abs_e < 1
