"""Key names, the generated KEYS.md, and transport configuration errors."""

from __future__ import annotations

import socket
from pathlib import Path

import pytest

from aba.transport import TransportConfig, TransportError, hub_config, open_session
from aba_proto import Keys
from aba_proto.keys import keys_markdown

ROOT = Path(__file__).resolve().parents[1]


def test_keys_md_is_generated_from_the_key_table() -> None:
    assert (ROOT / "proto" / "KEYS.md").read_text() == keys_markdown(), "regenerate: python -m aba_proto.keys > proto/KEYS.md"


def test_key_layout_and_parsing() -> None:
    k = Keys("robot7")
    assert k.alive("matcher", "matcher-3") == "aba/robot7/alive/matcher/matcher-3"
    assert k.parse_alive("aba/robot7/alive/matcher/matcher-3") == ("matcher", "matcher-3")
    assert k.parse_alive("aba/other/alive/matcher/matcher-3") is None
    assert k.status("sim", "sim-0") == "aba/robot7/sim/sim-0/status"


@pytest.mark.parametrize("bad", ["", "a/b", "*", "**", "$x", "@v", "a b", "x" * 80])
def test_bad_namespace_is_refused(bad: str) -> None:
    with pytest.raises(ValueError, match="invalid namespace"):
        Keys(bad)


def test_bad_endpoint_and_mode_are_refused() -> None:
    with pytest.raises(ValueError, match="endpoint"):
        TransportConfig(connect=("localhost:7447",))
    with pytest.raises(ValueError, match="mode"):
        TransportConfig(mode="broker")


def test_port_in_use_is_named() -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        with pytest.raises(TransportError, match=f"port {port} .*already in use"):
            open_session(hub_config(port))
