"""Numbers typed by a person: a point ``"x,y,z"``, a size ``"600x500"``, a list ``"0.5,1,2"``.

One parser for every option and table cell that holds numbers, so every
command accepts the same separators (commas, semicolons, white space, and
``x`` between the numbers of a size) and refuses bad text with the same
one-line message naming the input.
"""

from __future__ import annotations

import re
from collections.abc import Iterable
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import numpy as np

__all__ = ["parse_numbers"]

_SEPARATORS = re.compile(r"[,;\s]+|(?<=[\d.])[x×](?=[-+\d.])")
_WORDS = {1: "one", 2: "two", 3: "three", 4: "four", 6: "six", 16: "16"}


def _count_text(counts: tuple[int, ...]) -> str:
    return " or ".join(_WORDS.get(c, str(c)) for c in counts)


def parse_numbers(text, name: str, count: int | Iterable[int] | None = None, *,
                  positive: bool = False) -> np.ndarray:
    """The finite numbers in ``text`` as a float64 array, or a ``ValueError`` naming ``name``.

    ``count`` is the number of values wanted (an int, or the accepted counts);
    ``None`` accepts any number, none included. ``positive`` refuses zero and
    negative values.
    """
    import numpy as np  # here: every command imports this module to build its parser

    raw = str(text).strip()
    parts = [p for p in _SEPARATORS.split(raw) if p]
    try:
        values = np.array([float(p) for p in parts], dtype=np.float64)
    except ValueError:
        raise ValueError(f"{name}: {raw!r} is not a list of numbers (separate them by commas)"
                         ) from None
    if count is not None:
        counts = (int(count),) if isinstance(count, int | np.integer) else tuple(count)
        if values.size not in counts:
            raise ValueError(f"{name}: expected {_count_text(counts)} numbers, got "
                             f"{values.size} in {raw!r}")
    if not np.all(np.isfinite(values)):
        raise ValueError(f"{name}: {raw!r} holds a value that is not a finite number")
    if positive and np.any(values <= 0):
        raise ValueError(f"{name}: expected positive numbers, got {raw!r}")
    return values
