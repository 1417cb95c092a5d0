"""Input protocols and their parser."""

from __future__ import annotations

import numpy as np
import pytest

from plant.errors import ConfigError
from plant.protocols import parse


def test_step_off_follows_the_time_convention() -> None:
    u = parse("step-off:100").values(500)
    assert u.shape == (500,)
    assert np.all(u[:100] == 70.0) and np.all(u[100:] == 37.0)
    assert np.all(parse("step-off:150,60").values(200)[:150] == 60.0)


def test_other_kinds() -> None:
    np.testing.assert_array_equal(parse("constant:55").values(3), [55.0] * 3)
    pulses = parse("pulses:40,40,3").values(300)
    assert pulses[:40].tolist() == [70.0] * 40 and pulses[40:80].tolist() == [37.0] * 40
    assert pulses.sum() == 3 * 40 * 70.0 + (300 - 120) * 37.0
    ramp = parse("ramp:37,70,150").values(200)
    assert ramp[0] == 37.0 and ramp[75] == pytest.approx(53.5) and ramp[150] == 37.0
    pw = parse("piecewise:0=37,10=57,20=57").values(25)
    assert pw[5] == pytest.approx(47.0) and pw[24] == 57.0
    rnd = parse("random:7,25").values(100)
    assert np.all((rnd >= 37) & (rnd <= 70)) and len(np.unique(rnd)) == 4
    np.testing.assert_array_equal(rnd, parse("random:7,25").values(100))


@pytest.mark.parametrize(
    ("spec", "message"),
    [
        ("constant:80", "outside the device range"),
        ("step-off:100,30", "outside the device range"),
        ("warp:3", "unknown protocol"),
        ("pulses:40,40", "takes 3 to 4 arguments"),
        ("ramp:a,b,c", "must be numbers"),
        ("step-off:-5", ">= 0"),
        ("piecewise:0=37,0=40", "increase"),
    ],
)
def test_bad_specs(spec: str, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        parse(spec)
