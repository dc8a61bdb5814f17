"""Short names that follow the overrides: run names, model labels and summary headers.

A run of ``python -m pipelines.paper model.nodes.reservoir.sr=0.9 model.nodes.reservoir.lr=0.3``
is named ``paper sr=0.9 lr=0.3`` and its controllers' models ``...-esn-sr0p9-lr0p3-...``: a
dotted key is shown by its last component, or by as many last components as keep the keys of
one name apart (``reservoir.units`` / ``readout.units``). The full overrides stay in the
run's param ``hydra.overrides`` and tag ``tmaze.overrides``; names are for reading lists.
"""

from __future__ import annotations

import hashlib
import re
from collections.abc import Iterable, Sequence

RUN_NAME_MAX = 160
"""Longest run name [characters]: a column of MLflow's runs table, not a record (a search
trial: its fixed overrides, then its sampled values, which must still show)."""
LABEL_MAX = 60
"""Longest model label [characters] (the model name adds env, sensors, reservoir, run id)."""
LABEL_GROUPS = ("experiment", "debug", "world")
"""Config groups whose choice changes the controllers (they set model, trainer or
demonstrator keys): a model label names the chosen option."""
UNNAMED_PREFIXES = ("tracking", "hydra.", "force")
"""Override keys that do not change a result (where it is recorded, whether it is reused):
left out of names."""

_UNSAFE = re.compile(r"[^A-Za-z0-9_-]+")


def parse_override(override: str) -> tuple[str, str] | None:
    """``(key, value)`` of ``key=value`` / ``+key=value`` / ``++key=value``; None for a
    deletion (``~key``) or text without ``=``."""
    key, sep, value = override.partition("=")
    if not sep or key.startswith("~"):
        return None
    return key.lstrip("+"), value


def short_keys(keys: Iterable[str]) -> dict[str, str]:
    """Each dotted key by its last components: one, or as many as keep the keys distinct.

    >>> short_keys(["model.nodes.reservoir.sr", "model.nodes.reservoir.units", "env"])
    {'model.nodes.reservoir.sr': 'sr', 'model.nodes.reservoir.units': 'units', 'env': 'env'}
    >>> short_keys(["a.x.units", "b.x.units"])
    {'a.x.units': 'a.x.units', 'b.x.units': 'b.x.units'}
    """
    unique = list(dict.fromkeys(keys))
    parts = {k: k.split(".") for k in unique}
    depth = dict.fromkeys(unique, 1)
    while True:
        names = {k: ".".join(parts[k][-depth[k] :]) for k in unique}
        seen: dict[str, list[str]] = {}
        for key, name in names.items():
            seen.setdefault(name, []).append(key)
        grow = [k for same in seen.values() if len(same) > 1 for k in same]
        grow = [k for k in grow if depth[k] < len(parts[k])]
        if not grow:
            return names
        for key in grow:
            depth[key] += 1


def short_value(text: str) -> str:
    """An override's value for a name: a long float to 3 significant digits, spaces dropped
    (``0.9236547993389047`` -> ``0.924``, ``interval(0.5, 1.5)`` -> ``interval(0.5,1.5)``)."""
    try:
        number = float(text)
    except ValueError:
        return text.replace(" ", "")
    if re.fullmatch(r"[+-]?\d+", text.strip()) or len(text) <= 6:
        return text
    return f"{number:.3g}"


def named_overrides(overrides: Iterable[str]) -> list[tuple[str, str]]:
    """The ``(key, value)`` pairs a name shows: every override but those of
    :data:`UNNAMED_PREFIXES`, in order."""
    pairs = [p for p in (parse_override(o) for o in overrides) if p is not None]
    return [(k, v) for k, v in pairs if not k.startswith(UNNAMED_PREFIXES)]


def clip_name(text: str, limit: int, mark: str = "~") -> str:
    """``text`` cut to ``limit`` characters, the cut marked with ``mark``."""
    return text if len(text) <= limit else text[: limit - len(mark)].rstrip() + mark


def clip_distinct(text: str, limit: int, digits: int = 6) -> str:
    """``text``, or when it is longer than ``limit`` its first characters and ``-h`` + a
    short sha256 of the whole text, so two long names stay two names.

    >>> clip_distinct("esn-units300", 60)
    'esn-units300'
    >>> len(clip_distinct("esn-" + "k0p5-" * 20, 30))
    30
    """
    if len(text) <= limit:
        return text
    digest = "-h" + hashlib.sha256(text.encode()).hexdigest()[:digits]
    return text[: limit - len(digest)].rstrip("-_") + digest


def run_name(prefix: str, overrides: Sequence[str] | None, limit: int = RUN_NAME_MAX) -> str:
    """``<prefix> <short key>=<value> ...`` (``paper sr=0.9 lr=0.3``), at most ``limit``
    characters."""
    pairs = named_overrides(overrides or [])
    shorts = short_keys(k for k, _ in pairs)
    words = [prefix, *(f"{shorts[k]}={short_value(v)}" for k, v in pairs)]
    return clip_name(" ".join(w for w in words if w), limit)


def safe_part(text: str) -> str:
    """``text`` as part of an MLflow logged model name: letters, digits, ``_`` and ``-``
    only (MLflow refuses ``/ : . % " '``); a decimal point becomes ``p`` (``0.9`` ->
    ``0p9``), a leading minus ``m``, any other run of characters ``_``."""
    text = short_value(text)
    try:
        float(text)
    except ValueError:
        return _UNSAFE.sub("_", text).strip("_")
    text = text.replace("+", "")
    if text.startswith("-"):
        text = "m" + text[1:]
    return _UNSAFE.sub("_", text.replace(".", "p"))
