import json
import socket

import pytest

from gfmav.bus.session import check_endpoint, make_config, open_session
from gfmav.errors import GfmavError, LinkError

from .conftest import free_port, loopback, wait_until


@pytest.mark.parametrize(
    "endpoint",
    [
        "tcp/127.0.0.1",
        "127.0.0.1:7447",
        "tcp:127.0.0.1:7447",
        "tcp/127.0.0.1:70000",
        "tcp/127.0.0.1:0",
        "tcp/256.0.0.1:7447",
        "sctp/127.0.0.1:7447",
        "tcp/127.0.0.1:7447#iface=lo",
        "",
    ],
)
def test_malformed_endpoint_gives_one_line_link_error_naming_it(endpoint):
    with pytest.raises(LinkError) as info:
        open_session(connect=[endpoint])
    message = str(info.value)
    assert repr(endpoint) in message
    assert "\n" not in message
    assert isinstance(info.value, GfmavError) and isinstance(info.value, OSError)


def test_wellformed_endpoints_pass():
    for endpoint in (
        "tcp/127.0.0.1:7447",
        "udp/10.0.0.2:1",
        "tcp/[::1]:7447",
        "tcp/uav-3.lan:7447",
    ):
        assert check_endpoint(endpoint) == endpoint
    assert check_endpoint("tcp/127.0.0.1:0", listen=True) == "tcp/127.0.0.1:0"


def test_port_in_use_by_another_program_gives_link_error_naming_endpoint():
    with socket.socket() as squatter:
        squatter.bind(("127.0.0.1", 0))
        squatter.listen()
        endpoint = f"tcp/127.0.0.1:{squatter.getsockname()[1]}"
        with pytest.raises(LinkError, match=f"cannot listen on {endpoint}: address already in use"):
            open_session(listen=[endpoint])


def test_port_in_use_by_another_session_gives_link_error():
    endpoint = loopback()
    with open_session(listen=[endpoint]):
        with pytest.raises(
            LinkError, match=f"^cannot listen on {endpoint}: address already in use$"
        ):
            open_session(listen=[endpoint])


def test_config_has_explicit_endpoints_and_multicast_scouting_off():
    config = make_config(connect=["tcp/127.0.0.1:7447"], listen=["tcp/127.0.0.1:7448"])
    assert json.loads(config.get_json("scouting/multicast/enabled")) is False
    assert json.loads(config.get_json("mode")) == "peer"
    assert json.loads(config.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7447"]
    assert json.loads(config.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7448"]
    assert json.loads(config.get_json("open/return_conditions/connect_scouted")) is False


def test_config_file_is_read_and_arguments_override_it(tmp_path):
    path = tmp_path / "zenoh.json5"
    path.write_text('{ mode: "client", scouting: { multicast: { enabled: true } }, '
                    'connect: { endpoints: ["tcp/127.0.0.1:1"] } }')  # fmt: skip
    config = make_config(listen=["tcp/127.0.0.1:7448"], config_file=path)
    assert json.loads(config.get_json("mode")) == "peer"
    assert json.loads(config.get_json("scouting/multicast/enabled")) is False
    assert json.loads(config.get_json("connect/endpoints")) == ["tcp/127.0.0.1:1"]


def test_unreadable_config_file_gives_link_error_naming_it(tmp_path):
    path = tmp_path / "missing.json5"
    with pytest.raises(LinkError, match="missing.json5"):
        open_session(config_file=path)


def test_unknown_mode_is_refused():
    with pytest.raises(LinkError, match="mode 'server'"):
        open_session(mode="server")


def test_a_bare_string_is_one_endpoint():
    config = make_config(connect="tcp/127.0.0.1:7447")
    assert json.loads(config.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7447"]


def test_two_sessions_connect_over_loopback_and_close_as_context_managers():
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with open_session(listen=[endpoint]) as a, open_session(connect=[endpoint]) as b:
        wait_until(lambda: b.zid() in list(a.info.peers_zid()), what="peer seen")
    assert a.is_closed() and b.is_closed()


def test_connecting_to_an_absent_peer_does_not_block_opening():
    with open_session(connect=[loopback()]) as session:
        assert not session.is_closed()
