"""Table I: the paper's six configurations trained under one protocol, scored on the held-out
routes, in parts that skip once done (``python -m eval.table``)."""
