"""The method-agnostic parameter search: seeded tasks, scoring, tie-break, rejected configurations."""

from __future__ import annotations

import dataclasses

import numpy as np

from comparisons.tuning import evaluate, grid_product, seeded_spec, tune
from stt_sym.errors import SpecError
from stt_sym.task.spec import Box, Spec, SystemSettings


def _task() -> Spec:
    return Spec(
        t_c=4.0,
        initial=Box((-0.5, -0.5), (0.5, 0.5)),
        target=Box((1.5, -0.5), (2.5, 0.5)),
        system=SystemSettings("integrator"),
    )


@dataclasses.dataclass
class _Proportional:
    """u = k (c − x): reaches T by t_c for k large enough, overshoots nothing (first-order)."""

    centre: np.ndarray
    k: float

    def __call__(self, t, x):
        return self.k * (self.centre - np.asarray(x))


def _factory(spec: Spec, settings: dict, period: float):
    if settings["k"] < 0:
        raise SpecError(f"k={settings['k']}: expected k >= 0")
    return _Proportional(spec.target.center, settings["k"])


def test_seeded_spec_draws_x0_in_the_central_half_and_the_seeded_disturbance():
    spec = _task()
    a, b = seeded_spec(spec, 7, 0.3), seeded_spec(spec, 7, 0.3)
    assert a == b and a.disturbance.seed == 7 and a.disturbance.bound == 0.3
    assert np.all(np.abs(np.array(a.x0)) <= 0.25)  # central half of S = [-0.5, 0.5]²
    assert seeded_spec(spec, 7, 0.0).disturbance.kind == "none"


def test_tune_prefers_success_then_low_effort_and_records_rejections():
    # k = 0 never moves (fails), k = 2 and k = 4 both reach T (2 costs less effort), k = -1 is rejected
    grid = grid_product(k=(0.0, 4.0, 2.0, -1.0))
    res = tune(_factory, grid, seeds=(100, 101), spec=_task(), bound=0.1, period=0.05)
    assert res.best == {"k": 2.0}
    by_k = {r["config"]["k"]: r for r in res.rows}
    assert by_k[0.0]["successes"] == 0 and by_k[2.0]["successes"] == 2 == by_k[4.0]["successes"]
    assert by_k[2.0]["effort_mean"] < by_k[4.0]["effort_mean"]
    assert by_k[-1.0]["invalid"].startswith("k=-1") and by_k[-1.0]["successes"] == 0
    assert "(chosen)" in res.table() and res.to_dict()["best"] == {"k": 2.0}


def test_evaluate_summarises_the_runs():
    ev = evaluate(_factory, {"k": 2.0}, seeds=range(3), spec=_task(), bound=0.1, period=0.05)
    assert ev["runs"] == 3 and ev["successes"] == 3 and ev["collisions"] == 0
    assert ev["solve_ms_median"] is None  # a controller without solve records
