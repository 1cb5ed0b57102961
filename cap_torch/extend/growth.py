"""The kinds of growth, by the command-line option that asks for them: each a module with the
same contract,

    check(source, spec)                  refuse, before any frame is read, what it cannot grow
    grow(source, frames, spec)           -> (model, record): the grown model (its ``continuous``
                                         the continuous affordances its folder holds) and what
                                         was done, for the folder's metadata and card
    card_section(record, index, source, dataset, seed) -> str
                                         the model card's section on it, extension number
                                         ``index`` of the folder (Markdown)
    summary(record) -> str               the command's line on it

and :func:`cap_torch.extend.folder.write` writes every one of them the same way.
"""

from __future__ import annotations

import cap_torch.extend.adapt as adapt
import cap_torch.extend.affordance as affordance
import cap_torch.extend.category as category
import cap_torch.extend.continuous as continuous

#: Option (``--new-affordance`` -> "new_affordance") -> the module that grows it.
GROWTH = {"new_affordance": affordance, "new_category": category, "adapt": adapt, "continuous": continuous}
