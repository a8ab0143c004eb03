import pytest

from gfmav.bus import keys
from gfmav.errors import ConfigError, GfmavError


def test_keys_have_four_chunks_named_for_mission_agent_topic():
    assert keys.state_key("m1", "f2") == "gfmav/m1/f2/state"
    assert keys.telemetry_key("m1", "f2") == "gfmav/m1/f2/telemetry"
    assert keys.presence_key("m1", "f2") == "gfmav/m1/f2/presence"
    assert keys.ready_key("m1", "f2") == "gfmav/m1/f2/ready"


def test_wildcards_cover_every_agent_of_one_mission():
    assert keys.all_state_key("m1") == "gfmav/m1/*/state"
    assert keys.all_telemetry_key("m1") == "gfmav/m1/*/telemetry"
    assert keys.all_presence_key("m1") == "gfmav/m1/*/presence"
    assert keys.all_ready_key("m1") == "gfmav/m1/*/ready"


def test_agent_of_inverts_every_key_builder():
    for build in (keys.state_key, keys.telemetry_key, keys.presence_key, keys.ready_key):
        assert keys.agent_of(build("demo", "leader_0")) == "leader_0"
    assert keys.parse_key("gfmav/demo/a.b-c/ready") == ("demo", "a.b-c", "ready")


@pytest.mark.parametrize(
    "key",
    ["", "gfmav/m/a", "gfmav/m/a/state/x", "other/m/a/state", "gfmav/m/a/pose", "gfmav/m/*/state"],
)
def test_agent_of_refuses_foreign_keys(key):
    with pytest.raises(ConfigError, match="gfmav/<mission>/<agent>|cannot be a Zenoh key"):
        keys.agent_of(key)


@pytest.mark.parametrize(
    "name", ["", "a*", "a$b", "a#", "a?", "a/b", "a b", "-a", "é", "x" * 65, "a\n"]
)
def test_names_zenoh_would_misread_are_refused_in_one_line(name):
    with pytest.raises(ConfigError) as info:
        keys.state_key("m", name)
    assert isinstance(info.value, GfmavError)
    assert "\n" not in str(info.value).replace(repr(name), "")
    with pytest.raises(ConfigError, match="mission name"):
        keys.state_key(name, "a")


def test_non_string_name_is_refused():
    with pytest.raises(ConfigError, match="not a string"):
        keys.check_name(3)
