"""The comparison study lives in :mod:`stt_sym.study.engine` (the core runs every registered method,
the baselines included, through the registry); this module keeps the old import path."""

from stt_sym.study.engine import *  # noqa: F403
from stt_sym.study.engine import __all__  # noqa: F401
from stt_sym.study.engine import task_spec as _task_spec  # noqa: F401  (the old private name)
