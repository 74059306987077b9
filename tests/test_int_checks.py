"""cvptools._int_checks: the shared integer-argument check."""

import re

import numpy as np
import pytest

from cvptools._int_checks import check_int


@pytest.mark.parametrize("value", [1, 7, np.int64(3), np.int32(1)])
def test_accepts_python_and_numpy_integers(value):
    out = check_int(value, "n")
    assert out == int(value) and type(out) is int


def test_minimum_is_inclusive():
    assert check_int(0, "seed", 0) == 0
    with pytest.raises(ValueError, match=r"^seed must be an int >= 0, got -1$"):
        check_int(-1, "seed", 0)


@pytest.mark.parametrize("value", [True, False, 2.0, "3", None, np.float64(2)])
def test_rejects_non_integers_naming_the_argument(value):
    message = re.escape(f"views must be an int >= 2, got {value!r}")
    with pytest.raises(ValueError, match=f"^{message}$"):
        check_int(value, "views", 2)


def test_optional_passes_none_and_says_so():
    assert check_int(None, "tile", optional=True) is None
    with pytest.raises(ValueError, match=r"^tile must be None or an int >= 1, got 0$"):
        check_int(0, "tile", optional=True)


def test_unit_in_message():
    with pytest.raises(ValueError, match=r"^max_size must be an int >= 1 \(px\), got 0$"):
        check_int(0, "max_size", unit="px")
