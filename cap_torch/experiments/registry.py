"""The registry of learner pipelines: name -> :class:`~.fitted.Pipeline`.

:mod:`.learners` registers the classic and the learned pipeline; another is added by setting
``PIPELINES[name]``. It lives apart so that the settings can check ``pipelines`` against it.
"""

from __future__ import annotations

from typing import Any

#: The pipelines every run knows, registered when :mod:`.learners` is imported.
BUILTIN: tuple[str, ...] = ("classic", "learned")

#: pipeline name -> Pipeline.
PIPELINES: dict[str, Any] = {}


def known() -> tuple[str, ...]:
    """Every pipeline name a config may list."""
    return tuple(dict.fromkeys((*BUILTIN, *PIPELINES)))
