"""Values as error messages show them: `shown` keeps a message one readable line whatever the value (the ops'
checks and detr3d's config, CLI and loaders all use it)."""

from __future__ import annotations

import math
from typing import Any

__all__ = ["shown"]


def shown(value: Any, limit: int = 60) -> str:
    """``repr(value)`` cut to about ``limit`` characters: a 400-digit integer is shown by its magnitude
    (its repr may even exceed Python's ``int_max_str_digits``), a long string or list by its start and
    length."""
    if isinstance(value, int) and not isinstance(value, bool) and value.bit_length() > 128:
        article = "a negative" if value < 0 else "an"
        return f"{article} int of magnitude ~10**{int(value.bit_length() * math.log10(2))}"
    if isinstance(value, list | tuple):
        items = ", ".join(shown(v, limit) for v in value[:8]) + (", ..." if len(value) > 8 else "")
        text = f"[{items}]" if isinstance(value, list) else f"({items}{',' if len(value) == 1 else ''})"
    else:
        text = repr(value)
    return text if len(text) <= limit else f"{text[: limit - 3]}... ({len(text)} characters)"
