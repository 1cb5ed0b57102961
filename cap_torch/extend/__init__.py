"""Growing a trained model folder into a new one (``python -m cap_torch.extend``, see
:mod:`cap_torch.extend.__main__`): one module per kind of growth, all with one contract
(:mod:`~cap_torch.extend.growth`) — a new affordance (:mod:`~cap_torch.extend.affordance`), a new
category (:mod:`~cap_torch.extend.category`), an adaptation to an appearance condition
(:mod:`~cap_torch.extend.adapt`), a continuous affordance (:mod:`~cap_torch.extend.continuous`) —
what they start from (:mod:`~cap_torch.extend.source`), the one writer of the new folder
(:mod:`~cap_torch.extend.folder`) and its model card's section (:mod:`~cap_torch.extend.card`).
This module only re-exports."""

from cap_torch.extend.affordance import Embedded, embed_members, factors_from_z, grow_affordance
from cap_torch.extend.category import grow_category, p_of_new
from cap_torch.extend.folder import check_export, write
from cap_torch.extend.growth import GROWTH
from cap_torch.extend.source import (
    CANDIDATES,
    EPS,
    SPLIT,
    Part,
    Source,
    Spec,
    pooled_like,
    read_frames,
    read_source,
    split,
    split_rows,
)

__all__ = ["CANDIDATES", "EPS", "GROWTH", "SPLIT", "Embedded", "Part", "Source", "Spec", "check_export", "embed_members",
           "factors_from_z", "grow_affordance", "grow_category", "p_of_new", "pooled_like", "read_frames", "read_source", "split",
           "split_rows", "write"]
