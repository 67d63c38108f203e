"""Sound verification: interval arithmetic (:mod:`~stt_sym.verify.intervals`), the tube certificate
(:mod:`~stt_sym.verify.certify`), proven tube kinematics (:mod:`~stt_sym.verify.kinematics`), the
sampled-data certificate (:mod:`~stt_sym.verify.sampled`), between-sample run checks
(:mod:`~stt_sym.verify.intersample`) and adversarial tasks (:mod:`~stt_sym.verify.adversarial`)."""
