"""``aba lab chaos``: the system's reliability measured — faults injected into a supervised system
(:mod:`.faults`, audited by the sim's own step stream, :mod:`.audit`), malformed input on every
key (:mod:`.fuzz`), several controllers at once (:mod:`.load`) — and ``RELIABILITY.md`` generated
from the measurements (:mod:`.report`); the command is :mod:`.command`."""
