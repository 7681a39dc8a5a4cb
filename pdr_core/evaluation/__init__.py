"""Evaluation maths: quantities derived from a reference (:mod:`.reference`), the metrics (:mod:`.metrics`),
the baselines (:mod:`.baselines`) and the phone-heading helpers they share (:mod:`.heading`)."""
