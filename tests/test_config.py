import dataclasses
import tomllib

import pytest

from urbop.config import DEFAULT_CONFIG_PATH, Config, load_config
from urbop.errors import ConfigError


def test_default_file_lists_every_key_with_the_dataclass_default():
    data = tomllib.loads(DEFAULT_CONFIG_PATH.read_text())
    defaults = Config().to_dict()
    assert set(data) == set(defaults)
    for section, keys in defaults.items():
        assert set(data[section]) == set(keys), section
        for key, value in keys.items():
            file_value = data[section][key]
            if isinstance(value, float):
                assert file_value == pytest.approx(value), f"{section}.{key}"
            else:
                assert file_value == value, f"{section}.{key}"


def test_ball_inertia_gives_k():
    assert load_config().ball.k == pytest.approx(3 / 5)
    assert load_config(overrides={"ball.inertia": "solid"}).ball.k == pytest.approx(5 / 7)
    custom = load_config(overrides={"ball.inertia": "custom", "ball.inertia_factor": 0.5})
    assert custom.ball.k == pytest.approx(1 / 1.5)


def test_user_file_overrides_and_flags_override_file(tmp_path):
    f = tmp_path / "c.toml"
    f.write_text("[control]\nkp_rad_per_m = 0.5\n[sim]\nseed = 4\n")
    cfg = load_config(f, {"sim.seed": 9})
    assert cfg.control.kp_rad_per_m == 0.5
    assert cfg.sim.seed == 9
    assert cfg.control.kd_rad_s_per_m == Config().control.kd_rad_s_per_m


@pytest.mark.parametrize("text, match", [
    ("[control]\nkpp = 1\n", r"c\.toml: unknown key 'control\.kpp'"),
    ("[controll]\nkp_rad_per_m = 1\n", r"unknown section \[controll\]"),
    ("[control]\nkp_rad_per_m = 'high'\n", r"'control\.kp_rad_per_m': expected a number"),
    ("[control]\nkp_rad_per_m = -1\n", r"expected a number in \[0\.0, 50\.0\], got -1"),
    ("[sim]\nstart_mm = [1]\n", r"'sim\.start_mm': expected a list of 2 numbers"),
    ("[sim]\nrender = 1\n", r"'sim\.render': expected true or false"),
    ("[control]\ncontroller = 'mpcc'\n", r"expected one of 'pid', 'place', 'lqr', 'mpc'"),
    ("[control]\ncontroller = 'mpc'\n", r"'control\.controller' = 'mpc' plans the streamed arm"),
    ("[sim]\nstart_mm = [150.0, 0.0]\n", r"'sim\.start_mm' \[150\.0, 0\.0\] is off the plate"),
    ("[actuator]\nmove_time_s = 0.5\n", r"'actuator\.move_time_s' \(0\.5 s\) is longer than"),
    ("not toml = = 1", r"not valid TOML"),
])
def test_bad_config_names_key_file_and_expectation(tmp_path, text, match):
    f = tmp_path / "c.toml"
    f.write_text(text)
    with pytest.raises(ConfigError, match=match):
        load_config(f)


def test_missing_config_file(tmp_path):
    with pytest.raises(ConfigError, match="configuration file not found"):
        load_config(tmp_path / "nope.toml")


def test_configs_are_frozen():
    cfg = load_config()
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.control.kp_rad_per_m = 3.0  # type: ignore[misc]


def test_config_round_trips_through_toml(tmp_path):
    from urbop.config import config_toml
    cfg = load_config(overrides={"control.kp_rad_per_m": 0.123, "sim.start_mm": [1.5, -2.0],
                                 "robot.home_pose": [0.3, -0.1, 0.35, 3.14, 0.0, 0.0]})
    f = tmp_path / "full.toml"
    f.write_text(config_toml(cfg, "written by a test"))
    assert load_config(f) == cfg
