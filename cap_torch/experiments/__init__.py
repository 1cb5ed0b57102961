"""The chapter VI-VII experiments: protocols, both pipelines side by side, and the report.

``python -m cap_torch.experiments run --protocol all --out DIR`` writes ``DIR/report.md``.

- :mod:`.protocols`: the named protocols drawn from a recorded dataset (``large``, ``small``,
  ``new_affordance``, ``unbalanced``; ``utility`` measures the categorizations of ``small``);
- :mod:`.learners`: one ``fit`` / ``factors`` interface over the classic and learned models,
  and new-affordance learning on a frozen categorization;
- :mod:`.runner`: seeds, the results cache, progress; :mod:`.report` and :mod:`.plots`.
"""

from cap_torch.experiments.config import PROTOCOLS, ExperimentsConfig

__all__ = ["PROTOCOLS", "ExperimentsConfig"]
