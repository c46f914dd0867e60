"""deepleng_ctrl.checks: every bad scalar gets a ValueError that names the argument, and the
public constructors that use the checks refuse None, strings and NaN the same way."""

from __future__ import annotations

import math

import numpy as np
import pytest

from deepleng_ctrl.checks import check_integer, check_number, check_positive

NOT_NUMBERS = (None, "3", b"3", True, [3], {}, object())


@pytest.mark.parametrize("bad", NOT_NUMBERS + (math.nan, math.inf, -math.inf, 2.5, 0, -1))
def test_check_integer_refuses_and_names(bad):
    with pytest.raises(ValueError, match=r"^horizon must be an integer >= 1 \(steps\), got "):
        check_integer(bad, "horizon", 1, " (steps)")


def test_check_integer_converts():
    assert check_integer(3, "n") == 3 and type(check_integer(3.0, "n")) is int
    assert check_integer(np.int64(0), "seed", 0) == 0 and check_integer(np.float64(4.0), "n", 4) == 4


@pytest.mark.parametrize("bad", NOT_NUMBERS + (math.nan, math.inf, -math.inf))
def test_check_number_refuses_and_names(bad):
    with pytest.raises(ValueError, match=r"^gain must be a finite number, got "):
        check_number(bad, "gain")


@pytest.mark.parametrize("bad", NOT_NUMBERS + (math.nan, math.inf, 0.0, -1e-300))
def test_check_positive_refuses_and_names(bad):
    with pytest.raises(ValueError, match=r"^dt must be a finite number > 0 \[s\] \(why\), got "):
        check_positive(bad, "dt", "s", note=" (why)")


def test_check_positive_converts_and_allows_zero_on_request():
    assert check_positive(np.float32(0.5), "dt") == 0.5 and type(check_positive(2, "dt")) is float
    assert check_positive(0, "std", allow_zero=True) == 0.0
    with pytest.raises(ValueError, match=">= 0"):
        check_positive(-1.0, "std", allow_zero=True)
    assert check_number(-2, "x") == -2.0


def test_constructors_name_a_missing_argument(vehicle):
    """``None`` where a number belongs is the caller's error, named, not a TypeError."""
    from deepleng_ctrl.control.qp_tracker import QPTracker
    from deepleng_ctrl.control.tvlqr import TVLQR
    from deepleng_ctrl.sim import smooth_reference
    from deepleng_ctrl.sim.plant import rk4_step
    from deepleng_ctrl.studies.campaign import Execution, RunSettings

    ref = smooth_reference(vehicle, 2.0)
    with pytest.raises(ValueError, match="dt must be"):
        TVLQR(vehicle, ref, None)
    tv = TVLQR(vehicle, ref, 0.05)
    for kw in ({"horizon": None}, {"max_iter": None}, {"eps_abs": "1e-6"}):
        name = next(iter(kw))
        with pytest.raises(ValueError, match=f"{name} must be"):
            QPTracker(vehicle, ref, **{"dt": 0.05, "horizon": 10, "tvlqr": tv, **kw})
    for kw in ({"first_seed": None}, {"horizon": math.nan}, {"dt": None}):
        name = next(iter(kw))
        with pytest.raises(ValueError, match=f"{name} must be"):
            RunSettings(**kw)
    for kw in ({"workers": "2"}, {"retries": -1}, {"max_in_flight": 0}):
        with pytest.raises(ValueError, match=f"{next(iter(kw))} must be"):
            Execution(**kw)
    with pytest.raises(ValueError, match="settle must be"):
        RunSettings(settle=None)
    with pytest.raises(ValueError, match="dt must be"):
        rk4_step(vehicle, ref.state(0.0), ref.input(0.0), None)
