"""Helpers shared by the typed config dataclasses' ``from_dict`` readers."""

from __future__ import annotations

import dataclasses
from typing import Iterable, Mapping, Union

from .errors import InputValueError

__all__ = ["check_known_keys"]


def check_known_keys(what: str, data: Mapping, known: Union[type, Iterable[str]]) -> None:
    """Raise InputValueError naming ``what`` if ``data`` has keys outside ``known``.

    ``known`` is a dataclass type (its field names) or an iterable of names. A
    config file with a misspelt key is refused rather than silently ignored.
    """
    names = {f.name for f in dataclasses.fields(known)} if isinstance(known, type) else set(known)
    unknown = sorted(set(data) - names)
    if unknown:
        raise InputValueError(f"{what}: unknown keys {unknown}; expected a subset of {sorted(names)}")
