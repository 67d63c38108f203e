"""The task: sets, obstacles and deadline (:mod:`~stt_sym.task.spec`), the tube geometry written
once for NumPy and CasADi (:mod:`~stt_sym.task.geometry`), the plant models
(:mod:`~stt_sym.task.systems`) and the disturbances (:mod:`~stt_sym.task.disturbances`)."""
