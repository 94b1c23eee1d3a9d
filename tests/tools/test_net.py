"""TcpEndpoint: the address and life cycle every simulated TCP device shares."""

from __future__ import annotations

import pytest

from convoy_runtime.engine.errors import DeviceError
from convoy_runtime.tools.sim.firmware_board import FirmwareServer
from convoy_runtime.tools.sim.net import TcpEndpoint


class _Endpoint(TcpEndpoint):
    what = "test device"

    def __init__(self, *, port: int = 0) -> None:
        super().__init__(host="127.0.0.1", port=port)
        self.calls: list[str] = []

    def start(self) -> None:
        self.calls.append("start")
        if self._port == 0:
            self._port = 40123  # what a bind to port 0 would pick

    def close(self) -> None:
        self.calls.append("close")


def test_a_free_port_is_unknown_until_started() -> None:
    endpoint = _Endpoint()
    with pytest.raises(DeviceError, match="test device server is not started"):
        _ = endpoint.port
    with pytest.raises(DeviceError):
        _ = endpoint.url
    endpoint.start()
    assert endpoint.port == 40123
    assert endpoint.url == "socket://127.0.0.1:40123"


def test_a_fixed_port_is_known_before_start() -> None:
    endpoint = _Endpoint(port=5005)
    assert endpoint.host == "127.0.0.1"
    assert endpoint.url == "socket://127.0.0.1:5005"


def test_the_context_manager_starts_and_closes() -> None:
    with _Endpoint() as endpoint:
        assert endpoint.calls == ["start"]
    assert endpoint.calls == ["start", "close"]


def test_the_firmware_server_is_an_endpoint_like_the_python_boards_server() -> None:
    # Only the address is read: the board (simavr) is not needed.
    server = FirmwareServer(None, host="127.0.0.2", port=0)  # type: ignore[arg-type]
    with pytest.raises(DeviceError, match="firmware board server is not started"):
        _ = server.url
    assert FirmwareServer(None, port=6006).url == "socket://127.0.0.1:6006"  # type: ignore[arg-type]
