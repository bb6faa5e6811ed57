"""Parser conf validation: unknown keys and wrong types are errors, never ignored."""

from __future__ import annotations

import math

import pytest

from odoviz_server.errors import ConfError
from odoviz_server.model.parser_base import Parser, SamplingDefaults


class Dummy(Parser):
    name = "dummy"
    description = "test"
    dataset = "test"
    default_conf = {"camera": "left", "fps": 1.0, "model": 0, "flag": False}

    @classmethod
    def sniff(cls, path, head):
        return 0.0

    def load(self, path, conf, progress=None):
        raise NotImplementedError


def test_defaults_and_overrides():
    assert Dummy.resolve_conf(None) == dict(Dummy.default_conf)
    conf = Dummy.resolve_conf({"fps": 2, "camera": "right"})
    assert conf["fps"] == 2.0 and isinstance(conf["fps"], float) and conf["camera"] == "right"


@pytest.mark.parametrize("conf,match", [
    ({"fsp": 1.0}, "unknown conf key 'fsp'"),
    ({"fps": "fast"}, "must be float"),
    ({"fps": math.nan}, "must be float"),
    ({"fps": True}, "must be float"),
    ({"model": 1.5}, "must be int"),
    ({"flag": 1}, "must be bool"),
])
def test_bad_conf(conf, match):
    with pytest.raises(ConfError, match=match):
        Dummy.resolve_conf(conf)


def test_info_serialises_infinite_heading_threshold_as_none():
    assert SamplingDefaults(every_m=10).to_dict() == {"every_m": 10, "every_deg": None}
    assert Dummy.info().default_sampling["every_deg"] is None
