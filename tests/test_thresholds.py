"""One way to write an infinite threshold: null in JSON outputs, "∞"/"inf" for people."""

from __future__ import annotations

import json
import math

import pytest

from odoviz_server.model.parser_base import SamplingDefaults
from odoviz_server.model.thresholds import threshold_from_json, threshold_text, threshold_to_json


@pytest.mark.parametrize("value", [0.0, 0.5, 15.0, 1e9, math.inf])
def test_json_round_trip(value: float) -> None:
    written = threshold_to_json(value)
    assert threshold_from_json(json.loads(json.dumps(written))) == value


def test_infinity_is_null_and_numbers_stay_numbers() -> None:
    assert threshold_to_json(math.inf) is None and threshold_from_json(None) == math.inf
    assert threshold_to_json(15.0) == 15.0 and threshold_from_json(15) == 15.0


def test_text_for_people() -> None:
    assert [threshold_text(v) for v in (15.0, 0.5, 12.25, math.inf, None)] == ["15", "0.5", "12.25", "∞", "∞"]
    assert threshold_text(math.inf, "inf") == threshold_text(None, "inf") == "inf"  # the CLI: what one types
    assert threshold_text(-math.inf) == "-∞"


def test_parser_defaults_use_the_json_form() -> None:
    assert SamplingDefaults(every_m=10.0).to_dict() == {"every_m": 10.0, "every_deg": None}
    assert SamplingDefaults(every_m=12.0, every_deg=15.0).to_dict() == {"every_m": 12.0, "every_deg": 15.0}
