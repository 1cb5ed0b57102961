"""The chapter VI-VII experiments: protocols, both pipelines side by side, and the report.

``python -m cap_torch.experiments run --protocol all --out DIR`` writes ``DIR/report.md``.

- :mod:`.protocols`: the named protocols drawn from a recorded dataset (``large``, ``small``,
  ``new_affordance``, ``unbalanced``; ``utility`` measures the categorizations of ``small``);
- :mod:`.learners`: one ``fit`` / ``factors`` interface over every learner, and the registry of
  pipelines (:mod:`.classic_learners`, :mod:`.learned_learners`; types in :mod:`.fitted`);
- :mod:`.new_affordances`: new-affordance learning on a frozen categorization;
- :mod:`.runner`: seeds and progress, as plain functions; :mod:`.units` (what a unit computes),
  :mod:`.cache` (its key and storage), :mod:`.parallel` (worker processes);
- :mod:`.report`, :mod:`.claims` (one function per verdict) and :mod:`.plots`.
"""

from cap_torch.experiments.config import PROTOCOLS, ExperimentsConfig

__all__ = ["PROTOCOLS", "ExperimentsConfig"]
