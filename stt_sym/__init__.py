"""stt_sym: prescribed-time reach-avoid-stay control with spatiotemporal tubes, in CasADi.

Data flow (one module per stage)::

    spec.Spec ─▶ plan.plan_for ─▶ tubes.build_tube ─▶ certify.certify
                                        ├─▶ sampled.certify_sampled (a control period h)
                                        └─▶ control.STTController ─▶ simulate.simulate / codegen
"""

from stt_sym.certify import Certificate, certify
from stt_sym.control import STTController
from stt_sym.errors import PlanError, SpecError
from stt_sym.pipeline import Synthesis, synthesize
from stt_sym.plan import Plan, plan_for
from stt_sym.sampled import SampledCertificate, certify_sampled
from stt_sym.simulate import SimulationResult, simulate
from stt_sym.spec import Box, Spec, builtin_spec_path, load_spec, spec_from_dict
from stt_sym.systems import ControlAffineSystem, make_system
from stt_sym.tubes import Tube, build_tube

__version__ = "0.1.0"

__all__ = [
    "Box",
    "Certificate",
    "ControlAffineSystem",
    "Plan",
    "PlanError",
    "STTController",
    "SampledCertificate",
    "SimulationResult",
    "Spec",
    "SpecError",
    "Synthesis",
    "Tube",
    "build_tube",
    "builtin_spec_path",
    "certify",
    "certify_sampled",
    "load_spec",
    "make_system",
    "plan_for",
    "simulate",
    "spec_from_dict",
    "synthesize",
]
