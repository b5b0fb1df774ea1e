"""Key names, the generated KEYS.md, and transport configuration errors."""

from __future__ import annotations

from pathlib import Path

import pytest

from aba.runtime.transport import TransportConfig, hub_config
from aba_proto import Keys
from aba_proto.keys import keys_markdown

ROOT = Path(__file__).resolve().parents[2]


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


def test_shared_memory_stays_on_unless_turned_off() -> None:
    """Large payloads travel through shared memory between local processes; off is a choice."""
    assert hub_config(7447).to_zenoh().get_json("transport/shared_memory/enabled") == "true"
    assert TransportConfig(shared_memory=False).to_zenoh().get_json("transport/shared_memory/enabled") == "false"
    extra = TransportConfig(extra={"transport/shared_memory/enabled": "false"})  # extra is applied last
    assert extra.to_zenoh().get_json("transport/shared_memory/enabled") == "false"








