"""The integer-argument check shared by the public functions (torch-free, so that
:mod:`cvptools.runtime` can use it before torch is imported)."""

from __future__ import annotations

import numbers

__all__ = ["check_int"]


def check_int(value: object, name: str, minimum: int = 1, *, optional: bool = False,
              unit: str = "") -> int | None:
    """``value`` as an ``int`` if it is an integer ``>= minimum``, else raise ``ValueError``.

    Python and NumPy integers pass; ``bool`` does not (``True`` is not a count).

    Args:
        value: the argument.
        name: its name in the error message.
        minimum: the smallest allowed value.
        optional: ``None`` passes (and is returned).
        unit: the value's unit, given in the error message (e.g. ``"px"``).

    Returns:
        ``int(value)``, or None for an allowed None.

    Raises:
        ValueError: naming ``name``, the allowed range and the value given.
    """
    if value is None and optional:
        return None
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < minimum:
        what = ("None or " if optional else "") + f"an int >= {minimum}"
        if unit:
            what += f" ({unit})"
        raise ValueError(f"{name} must be {what}, got {value!r}")
    return int(value)
