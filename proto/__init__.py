"""The wire protocol of ABA (imported as ``aba_proto``; the folder is ``proto/``).

- :mod:`aba_proto.codec`: msgpack envelope, validation, :class:`ProtocolError`.
- :mod:`aba_proto.messages`: one dataclass per wire message.
- :mod:`aba_proto.keys`: every Zenoh key expression (documented in ``proto/KEYS.md``).
- :mod:`aba_proto.spaces`: the action and proprioception vector layouts.
"""

from .codec import MEDIA_TYPE, Message, ProtocolError, decode, encode, encoding_of, prepare, registered_types
from .keys import DEFAULT_NAMESPACE, SERVICES, Keys
from .messages import (
    ActFromEmbeddingsRequest,
    ActionChunk,
    ActReply,
    ActRequest,
    Embedding,
    EncodeReply,
    EncodeRequest,
    EpisodeSummary,
    ErrorReply,
    FeedbackReply,
    FeedbackRequest,
    MatchReply,
    MatchRequest,
    Observation,
    OODVerdict,
    ResetRequest,
    ServiceStatus,
)

__all__ = [
    "DEFAULT_NAMESPACE",
    "MEDIA_TYPE",
    "SERVICES",
    "ActFromEmbeddingsRequest",
    "ActReply",
    "ActRequest",
    "ActionChunk",
    "Embedding",
    "EncodeReply",
    "EncodeRequest",
    "EpisodeSummary",
    "ErrorReply",
    "FeedbackReply",
    "FeedbackRequest",
    "Keys",
    "MatchReply",
    "MatchRequest",
    "Message",
    "OODVerdict",
    "Observation",
    "ProtocolError",
    "ResetRequest",
    "ServiceStatus",
    "decode",
    "encode",
    "encoding_of",
    "prepare",
    "registered_types",
]
