"""Planning in pure numbers: intersection intervals and detour candidates
(:mod:`~stt_sym.plan.detours`), effort lower bounds (:mod:`~stt_sym.plan.bounds`)."""
