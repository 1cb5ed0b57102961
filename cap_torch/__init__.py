"""cap_torch: affordance prediction through a learned object categorization.

Subpackages and modules:

- ``cap_torch.sim``: MuJoCo office world, affordance experiments, LeRobot dataset recording.
- ``cap_torch.models``: CNN encoder, mixture category head, affordance heads, CA likelihoods.
- ``cap_torch.classic``: the reference pipeline (histogram features, Gaussian mixtures, IRLS).
- ``cap_torch.inference``: eqs. 60-62 shared by the learned and the classic models.
- ``cap_torch.metrics`` / ``cap_torch.utility``: evaluation and category utility.
- ``cap_torch.experiments``: the protocols that regenerate the report.
"""

__version__ = "0.1.0"
