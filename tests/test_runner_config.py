"""Profile and station configuration: the shipped files load, mistakes are named."""

from __future__ import annotations

from pathlib import Path

import pytest

from station.config import (
    DEFAULT_PROFILE,
    REPO_ROOT,
    ConfigError,
    config_hash,
    load_profile,
    load_station_config,
    profile_from_dict,
    profile_with,
)
from station.srt.sequences import TABLE1_ORDER


def test_default_profile_loads_with_all_table1_sequences() -> None:
    p = load_profile()
    assert [s.id for s in p.sequences] == list(TABLE1_ORDER)
    assert p.optimise_schedule and p.window_s == 10.0 and p.max_attempts == 3
    # Limits are given in ppm/urad/ug and held in SI.
    assert p.limits["kxx"].max_abs == pytest.approx(5000e-6)
    assert p.limits["lx"].max_sigma == pytest.approx(200e-6 * 9.80665)
    assert profile_from_dict(p.as_dict()).sha256() == p.sha256()


def test_example_station_config_loads() -> None:
    c = load_station_config(REPO_ROOT / "station.example.toml")
    assert c.station_name == "bench-1" and c.site.latitude_deg == 45.0
    assert c.imu.codec == "kvh1750" and c.fixture.port == 502
    assert c.web_host == "127.0.0.1" and c.mes_url is None


def _body() -> dict:
    return load_profile().as_dict()


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda b: b["motion"].pop("rate_dps") and b["profile"].pop("name"),
         "Config 'profile.name' is missing, and has no default."),
        (lambda b: b["motion"].update(rate_dps="fast"),
         "Config 'motion.rate_dps' must be a number, got 'fast'."),
        (lambda b: b["motion"].update(rate_dps=-1.0),
         "Config 'motion.rate_dps' must be a number > 0, got -1.0."),
        (lambda b: b["windows"].update(lenght_s=3.0), "unknown Config 'windows.lenght_s'"),
        (lambda b: b["sequences"].update(order=["1", "99"]), "unknown id '99'"),
        (lambda b: b["limits"]["groups"].update(gyro_scal={"max_abs": 1}),
         "Config 'limits.groups.gyro_scal' must be a parameter group"),
        (lambda b: b["windows"].update(averaging="median"), "Config 'windows.averaging' must be"),
        (lambda b: b["sequences"].update(custom=[{"id": "c1", "inner_deg": 0, "outer_deg": 0,
                                                  "rotations": [["X", 90]]}]),
         "Config 'sequences.custom[0]'"),
    ],
)
def test_profile_mistakes_are_named(change, message: str) -> None:
    body = _body()
    change(body)
    with pytest.raises(ConfigError) as e:
        profile_from_dict(body, "profiles/x.toml")
    assert str(e.value).startswith("profiles/x.toml: ")
    assert message in str(e.value)


def test_custom_sequence_and_per_parameter_limit() -> None:
    body = _body()
    body["sequences"]["custom"] = [{"id": "my1", "inner_deg": 0.0, "outer_deg": 0.0,
                                    "rotations": [["Y", 720.0]]}]
    body["sequences"]["order"] = ["my1", "2"]
    body["limits"]["params"] = {"kxx": {"max_abs": 100.0}}
    p = profile_from_dict(body)
    assert p.sequences[0].id == "my1" and p.sequences[0].total_angle_deg == 720.0
    assert p.limits["kxx"].max_abs == pytest.approx(100e-6)
    assert p.limits["kyy"].max_abs == pytest.approx(5000e-6)


def test_profile_with_revalidates() -> None:
    p = profile_with(load_profile(), **{"windows.length_s": 2.0})
    assert p.window_s == 2.0
    with pytest.raises(ConfigError, match=r"windows\.length_s"):
        profile_with(p, **{"windows.length_s": 0})


def test_station_config_errors(tmp_path: Path) -> None:
    f = tmp_path / "station.toml"
    f.write_text((REPO_ROOT / "station.example.toml").read_text().replace(
        "latitude_deg = 45.0", "latitude_deg = 145.0"))
    with pytest.raises(ConfigError, match=r"Config 'site.latitude_deg' must be a number <= 90"):
        load_station_config(f)
    f.write_text("[station]\nname = 'x'\n")
    with pytest.raises(ConfigError, match=r"Config 'site' is missing, and has no default\."):
        load_station_config(f)
    f.write_text("not = [toml")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_station_config(f)
    with pytest.raises(ConfigError, match="not found"):
        load_station_config(tmp_path / "nope.toml")
    f.write_text((REPO_ROOT / "station.example.toml").read_text().replace(
        'codec = "kvh1750"', 'codec = "kvh9999"'))
    with pytest.raises(ConfigError, match=r"Config 'imu'.*codec"):
        load_station_config(f)


def test_config_hash_is_stable_and_sensitive() -> None:
    b = _body()
    assert config_hash(b) == config_hash(_body())
    b["windows"]["length_s"] = 11.0
    assert config_hash(b) != config_hash(_body())
    assert DEFAULT_PROFILE.is_file()
