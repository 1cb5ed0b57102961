"""The parts of ``benchmarks/bench_generalization.py``: :mod:`.recipes` (recordings, variants,
paths), :mod:`.runs` (one run and its scores), :mod:`.pools` (pooled kept models), :mod:`.report`
(the page and its figures)."""
