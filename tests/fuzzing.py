"""Helpers shared by the property-based fuzz tests of the file readers.

A reader under fuzzing must return, or raise ``ValueError`` / ``OSError`` whose message names
the file, and must not allocate much more than the file holds.
"""

from __future__ import annotations

import struct
import tracemalloc
from collections.abc import Callable
from pathlib import Path

from hypothesis import strategies as st

#: Memory any read may use whatever the file (interpreter and library overhead), bytes.
BUDGET = 64 * 1024 * 1024

#: Byte edits of a valid file: ``(where in [0, 1], byte, op)``; ``op`` "set" replaces the byte
#: there, "cut" truncates the file there, "ins" inserts the byte, "count" overwrites 8 bytes
#: with a large little-endian integer (see :func:`apply_edits`).
EDIT = st.tuples(st.floats(0, 1), st.integers(0, 255), st.sampled_from(["set", "cut", "ins"]))


def edits(max_size: int = 4, ops: tuple[str, ...] = ("set", "cut", "ins")):
    """A strategy for a list of 1 .. ``max_size`` byte edits using ``ops``."""
    return st.lists(st.tuples(st.floats(0, 1), st.integers(0, 255), st.sampled_from(ops)),
                    min_size=1, max_size=max_size)


def apply_edits(data: bytes, changes, big: int = 0) -> bytes:
    """``data`` with the byte edits of :func:`edits` applied in order."""
    out = bytearray(data)
    for where, byte, op in changes:
        i = int(where * max(0, len(out) - 1))
        if op == "set" and out:
            out[i] = byte
        elif op == "cut":
            del out[i:]
        elif op == "ins":
            out[i:i] = bytes([byte])
        elif op == "count" and len(out) >= i + 8:  # a count or id field made huge
            out[i:i + 8] = struct.pack("<Q", big)
    return bytes(out)


def check_read(read: Callable[[Path], object], path: Path, size: int,
               per_byte: int = 200) -> None:
    """``read(path)`` returns or raises ValueError / OSError naming ``path`` (its full path or
    name), with peak traced memory below :data:`BUDGET` + ``per_byte * size``."""
    tracemalloc.start()
    try:
        read(path)
    except (ValueError, OSError) as exc:
        assert str(path) in str(exc) or path.name in str(exc), repr(exc)
    finally:
        _, peak = tracemalloc.get_traced_memory()
        tracemalloc.stop()
    assert peak < BUDGET + per_byte * size, (peak, size)
