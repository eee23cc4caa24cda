"""``mavlink.time_base = "autopilot"`` with the px4 profile is refused in one line: PX4 maps each
ODOMETRY stamp with its own TIMESYNC offset once converged (``Timesync::sync_stamp``), so a stamp
already on PX4's clock would be mapped twice."""

from __future__ import annotations

import pytest
from skynav.config import ConfigError, from_dict


def test_autopilot_time_base_with_px4_is_a_one_line_configuration_error():
    with pytest.raises(ConfigError) as exc:
        from_dict({"mavlink": {"profile": "px4", "time_base": "autopilot"}}, "skynav.toml")
    text = str(exc.value)
    assert "\n" not in text and text.startswith("skynav.toml: mavlink.time_base")
    assert "mapped twice" in text


@pytest.mark.parametrize("profile, base", [("ardupilot", "autopilot"), ("px4", "local"),
                                           ("ardupilot", "local")])
def test_the_other_combinations_stay_valid(profile, base):
    cfg = from_dict({"mavlink": {"profile": profile, "time_base": base}})
    assert (cfg["mavlink"]["profile"], cfg["mavlink"]["time_base"]) == (profile, base)


def test_the_output_refuses_it_too():
    from skynav.outputs.mavlink_output import MavlinkOutputConfig

    with pytest.raises(ValueError, match="mapped twice"):
        MavlinkOutputConfig(profile="px4", time_base="autopilot")
