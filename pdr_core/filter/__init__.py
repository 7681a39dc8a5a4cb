"""The filter: the state and its Lie maths (:mod:`.lie`), the step functions with their Jacobians
(:mod:`.iekf`), the measurement models (:mod:`.measurements`), what both loops share (:mod:`.inputs`), the
per-step reference loop (:mod:`.loop`) and the fast loop (:mod:`.fast`). NumPy only; nothing here reads files."""
