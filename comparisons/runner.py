"""The comparison study lives in :mod:`stt_sym.study` (the core runs every registered method,
the baselines included, through the registry); this module keeps the old import path."""

from stt_sym.study import *  # noqa: F403
from stt_sym.study import __all__  # noqa: F401
