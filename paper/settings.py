"""Shared paths and settings of the paper reproduction (one place for all scripts)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path

import matplotlib

matplotlib.use("Agg")

from stt_sym import builtin_spec_path, load_spec
from stt_sym.task.spec import DisturbanceSettings, Spec

ROOT = Path(__file__).resolve().parent
DEFAULT_OUT = ROOT / "out"
FORMATS = ("png", "pdf")
#: The disturbance of the "disturbed" case: seeded random, ‖w‖∞ ≤ 1 m/s (NOTES.md, "disturbance").
DISTURBANCE = DisturbanceSettings(kind="random", bound=1.0, frequency=0.2, seed=1)
#: Control period [s] of every method's sampled-data loop (ZOH), the same for all.
PERIOD = 0.02
#: Tube variants of the paper reproduction: (kind, smooth mode).
STT_VARIANTS = (
    ("smooth", "paper"),
    ("smooth", "guarded"),
    ("closed-form", None),
    ("circumvent", None),
    ("optimal", None),
)
#: The baselines of the results table: (method token, settings); the reference is solved for the
#: task's x0 over every certified route (fast mode: the planner's route only).
BASELINES = (("mpc", {}), ("cbf-qp", {}), ("reference", {"all_routes": True}))


@dataclass
class Context:
    """What every script receives: where to write, fast or full, and a cache of shared runs."""

    out: Path = DEFAULT_OUT
    fast: bool = False
    cache: dict = field(default_factory=dict)
    written: list = field(default_factory=list)

    @property
    def case(self) -> Spec:
        spec = load_spec(builtin_spec_path("paper_case"))
        return spec

    def disturbed(self, spec: Spec) -> Spec:
        return dataclasses.replace(spec, disturbance=DISTURBANCE)

    def save(self, fig, name: str) -> None:
        from stt_sym.study.plotting import save

        self.out.mkdir(parents=True, exist_ok=True)
        self.written.extend(save(fig, self.out / name, formats=FORMATS))
