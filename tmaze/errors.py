"""The errors a bad configuration raises, and the name rule every named thing follows.

Kept apart from :mod:`tmaze.config` so that the graph builder, which a logged controller
carries as its own code, needs nothing of the config validation (budgets, geometry, stages).
"""

from __future__ import annotations

import re
from typing import Any


class ConfigError(ValueError):
    """A configuration value outside what the framework accepts.

    The message is one line: ``<dotted.key>: <problem>; allowed: <what is allowed>``. The
    exception pickles (its ``args`` are the constructor's), so a sweep worker can send it back.
    """

    def __init__(self, key: str, problem: str, allowed: str) -> None:
        super().__init__(key, problem, allowed)
        self.key = key
        self.problem = problem
        self.allowed = allowed

    def __str__(self) -> str:
        return f"{self.key}: {self.problem}; allowed: {self.allowed}"


def shown(value: Any, limit: int = 80) -> str:
    """``repr(value)``, clipped to ``limit`` characters so an error stays one short line."""
    text = repr(value)
    return text if len(text) <= limit else f"{text[: limit - 5]}...{text[-2:]}"


#: Names used in paths, MLflow experiment/run/model names and cell keys.
NAME_PATTERN = re.compile(r"[A-Za-z0-9_.-]+")
#: Longest name: it becomes a path component (255 bytes) and part of MLflow run, experiment
#: and model names (250 characters) together with other parts.
NAME_MAX_LENGTH = 100
NAME_ALLOWED = (
    f"a name of at most {NAME_MAX_LENGTH} letters, digits, '_', '.' and '-' (not '.' or '..')"
)


def is_safe_name(value: Any) -> bool:
    """Whether ``value`` is a string matching :data:`NAME_PATTERN`, other than ``.``/``..``,
    of at most :data:`NAME_MAX_LENGTH` characters."""
    return (
        isinstance(value, str)
        and len(value) <= NAME_MAX_LENGTH
        and NAME_PATTERN.fullmatch(value) is not None
        and value not in (".", "..")
    )
