"""HTMapParams: presets, validation naming the parameter, job dicts with project or ROS names."""

from __future__ import annotations

import pytest

from odoviz_server.errors import ConfError
from odoviz_server.htmap.htmap_params import CODE_DEFAULTS, LAUNCH_DEFAULTS, PRESETS, HTMapParams


def test_presets_hold_the_reference_values() -> None:
    assert HTMapParams() == LAUNCH_DEFAULTS == PRESETS["launch"]
    assert (LAUNCH_DEFAULTS.t_llc, LAUNCH_DEFAULTS.t_inliers, LAUNCH_DEFAULTS.disc_recent,
            LAUNCH_DEFAULTS.loc_max_images, LAUNCH_DEFAULTS.t_loop, LAUNCH_DEFAULTS.inliers_step) \
        == (0.65, 45, 300, 500, 0.8, 40)
    assert (CODE_DEFAULTS.t_llc, CODE_DEFAULTS.t_inliers, CODE_DEFAULTS.disc_recent,
            CODE_DEFAULTS.loc_max_images, CODE_DEFAULTS.t_loop, CODE_DEFAULTS.inliers_step) \
        == (0.6, 50, 70, 300, 0.75, 15)
    for p in (LAUNCH_DEFAULTS, CODE_DEFAULTS):
        assert (p.t_nn, p.match_ratio, p.min_hyp, p.max_total_kps, p.filter_mode) == (0.2, 0.8, 20, 1000, "original")


@pytest.mark.parametrize(("key", "value"), [
    ("disc_recent", 0), ("disc_recent", 1.5), ("loc_max_images", 0), ("t_inliers", -1), ("min_hyp", True),
    ("match_ratio", 1.5), ("diffuse", -0.1), ("t_llc", float("nan")), ("t_nn", "0.2"),
    ("filter_mode", "new"), ("kernel", "box"), ("image_likelihood", "x"), ("verification", 1),
    ("kernel_sigma", 0.0),
])
def test_bad_values_name_the_parameter(key: str, value: object) -> None:
    with pytest.raises(ConfError, match=key):
        HTMapParams(**{key: value})  # type: ignore[arg-type]


def test_original_mode_needs_the_small_n_rule() -> None:
    with pytest.raises(ConfError, match="small_n_uniform"):
        HTMapParams(small_n_uniform=False)
    assert not HTMapParams(filter_mode="fixed", small_n_uniform=False).small_n_uniform


def test_from_dict_accepts_ros_names_and_rejects_unknown_keys() -> None:
    p = HTMapParams.from_dict({"locLC_thresh": 0.7, "imageLC_min_inliers": 60, "imageLC_disc_recent": 5,
                               "max_sim_newnode": 1, "filter_mode": "fixed"})
    assert (p.t_llc, p.t_inliers, p.disc_recent, p.t_nn, p.filter_mode) == (0.7, 60, 5, 1.0, "fixed")
    assert isinstance(p.t_nn, float)
    assert HTMapParams.from_dict({}, base=CODE_DEFAULTS) == CODE_DEFAULTS
    with pytest.raises(ConfError, match="unknown HTMap parameter 'nope'"):
        HTMapParams.from_dict({"nope": 1})
    with pytest.raises(ConfError, match="twice"):
        HTMapParams.from_dict({"t_llc": 0.5, "locLC_thresh": 0.6})
    with pytest.raises(ConfError, match="disc_recent"):
        HTMapParams.from_dict({"imageLC_disc_recent": 0})


def test_to_dict_round_trips_and_sweep_values() -> None:
    p = CODE_DEFAULTS.replace(t_inliers=7)
    assert HTMapParams.from_dict(p.to_dict()) == p
    assert LAUNCH_DEFAULTS.sweep_values() == [20, 60, 100, 140, 180]
    assert CODE_DEFAULTS.sweep_values()[:3] == [20, 35, 50]
