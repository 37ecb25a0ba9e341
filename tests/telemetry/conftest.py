import socket

import pytest

from hil.telemetry.session import open_session


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def zpair():
    """Two connected loopback sessions (a listener and a connector) on a free port."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    a = open_session("plant", listen=[ep], connect=[])
    b = open_session("dashboard", listen=[], connect=[ep])
    try:
        yield a, b
    finally:
        b.close()
        a.close()
