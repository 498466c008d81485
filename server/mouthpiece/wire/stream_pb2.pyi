from google.protobuf.internal import containers as _containers
from google.protobuf.internal import enum_type_wrapper as _enum_type_wrapper
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class SampleEncoding(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    SAMPLE_ENCODING_UNSPECIFIED: _ClassVar[SampleEncoding]
    SAMPLE_ENCODING_PCM16LE: _ClassVar[SampleEncoding]
    SAMPLE_ENCODING_OPUS: _ClassVar[SampleEncoding]

class FapUnit(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    FAP_UNIT_UNSPECIFIED: _ClassVar[FapUnit]
    FAP_UNIT_MNS: _ClassVar[FapUnit]
    FAP_UNIT_MW: _ClassVar[FapUnit]
    FAP_UNIT_ENS: _ClassVar[FapUnit]
    FAP_UNIT_ES: _ClassVar[FapUnit]
    FAP_UNIT_IRISD: _ClassVar[FapUnit]
    FAP_UNIT_AU: _ClassVar[FapUnit]

class ErrorCode(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    ERROR_CODE_UNSPECIFIED: _ClassVar[ErrorCode]
    ERROR_CODE_BAD_MESSAGE: _ClassVar[ErrorCode]
    ERROR_CODE_UNEXPECTED_MESSAGE: _ClassVar[ErrorCode]
    ERROR_CODE_PROTOCOL_VERSION: _ClassVar[ErrorCode]
    ERROR_CODE_UNKNOWN_MODEL: _ClassVar[ErrorCode]
    ERROR_CODE_UNSUPPORTED_ENCODING: _ClassVar[ErrorCode]
    ERROR_CODE_UNSUPPORTED_SAMPLE_RATE: _ClassVar[ErrorCode]
    ERROR_CODE_UNSUPPORTED_FAP_RATE: _ClassVar[ErrorCode]
    ERROR_CODE_MESSAGE_TOO_LARGE: _ClassVar[ErrorCode]
    ERROR_CODE_OUT_OF_ORDER: _ClassVar[ErrorCode]
    ERROR_CODE_TOO_MANY_SESSIONS: _ClassVar[ErrorCode]
    ERROR_CODE_IDLE_TIMEOUT: _ClassVar[ErrorCode]
    ERROR_CODE_TOO_SLOW: _ClassVar[ErrorCode]
    ERROR_CODE_UNAUTHORIZED: _ClassVar[ErrorCode]
    ERROR_CODE_ROOM_FULL: _ClassVar[ErrorCode]
    ERROR_CODE_INTERNAL: _ClassVar[ErrorCode]
    ERROR_CODE_SHUTTING_DOWN: _ClassVar[ErrorCode]

class Role(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    ROLE_UNSPECIFIED: _ClassVar[Role]
    ROLE_STUDENT: _ClassVar[Role]
    ROLE_TEACHER: _ClassVar[Role]
SAMPLE_ENCODING_UNSPECIFIED: SampleEncoding
SAMPLE_ENCODING_PCM16LE: SampleEncoding
SAMPLE_ENCODING_OPUS: SampleEncoding
FAP_UNIT_UNSPECIFIED: FapUnit
FAP_UNIT_MNS: FapUnit
FAP_UNIT_MW: FapUnit
FAP_UNIT_ENS: FapUnit
FAP_UNIT_ES: FapUnit
FAP_UNIT_IRISD: FapUnit
FAP_UNIT_AU: FapUnit
ERROR_CODE_UNSPECIFIED: ErrorCode
ERROR_CODE_BAD_MESSAGE: ErrorCode
ERROR_CODE_UNEXPECTED_MESSAGE: ErrorCode
ERROR_CODE_PROTOCOL_VERSION: ErrorCode
ERROR_CODE_UNKNOWN_MODEL: ErrorCode
ERROR_CODE_UNSUPPORTED_ENCODING: ErrorCode
ERROR_CODE_UNSUPPORTED_SAMPLE_RATE: ErrorCode
ERROR_CODE_UNSUPPORTED_FAP_RATE: ErrorCode
ERROR_CODE_MESSAGE_TOO_LARGE: ErrorCode
ERROR_CODE_OUT_OF_ORDER: ErrorCode
ERROR_CODE_TOO_MANY_SESSIONS: ErrorCode
ERROR_CODE_IDLE_TIMEOUT: ErrorCode
ERROR_CODE_TOO_SLOW: ErrorCode
ERROR_CODE_UNAUTHORIZED: ErrorCode
ERROR_CODE_ROOM_FULL: ErrorCode
ERROR_CODE_INTERNAL: ErrorCode
ERROR_CODE_SHUTTING_DOWN: ErrorCode
ROLE_UNSPECIFIED: Role
ROLE_STUDENT: Role
ROLE_TEACHER: Role

class ClientMessage(_message.Message):
    __slots__ = ("hello", "audio", "end", "join", "leave", "mute")
    HELLO_FIELD_NUMBER: _ClassVar[int]
    AUDIO_FIELD_NUMBER: _ClassVar[int]
    END_FIELD_NUMBER: _ClassVar[int]
    JOIN_FIELD_NUMBER: _ClassVar[int]
    LEAVE_FIELD_NUMBER: _ClassVar[int]
    MUTE_FIELD_NUMBER: _ClassVar[int]
    hello: Hello
    audio: AudioChunk
    end: End
    join: Join
    leave: Leave
    mute: Mute
    def __init__(self, hello: _Optional[_Union[Hello, _Mapping]] = ..., audio: _Optional[_Union[AudioChunk, _Mapping]] = ..., end: _Optional[_Union[End, _Mapping]] = ..., join: _Optional[_Union[Join, _Mapping]] = ..., leave: _Optional[_Union[Leave, _Mapping]] = ..., mute: _Optional[_Union[Mute, _Mapping]] = ...) -> None: ...

class ServerMessage(_message.Message):
    __slots__ = ("ready", "faps", "error", "end", "room_state", "presence", "participant_audio", "participant_faps")
    READY_FIELD_NUMBER: _ClassVar[int]
    FAPS_FIELD_NUMBER: _ClassVar[int]
    ERROR_FIELD_NUMBER: _ClassVar[int]
    END_FIELD_NUMBER: _ClassVar[int]
    ROOM_STATE_FIELD_NUMBER: _ClassVar[int]
    PRESENCE_FIELD_NUMBER: _ClassVar[int]
    PARTICIPANT_AUDIO_FIELD_NUMBER: _ClassVar[int]
    PARTICIPANT_FAPS_FIELD_NUMBER: _ClassVar[int]
    ready: Ready
    faps: FapFrames
    error: Error
    end: End
    room_state: RoomState
    presence: Presence
    participant_audio: ParticipantAudio
    participant_faps: ParticipantFaps
    def __init__(self, ready: _Optional[_Union[Ready, _Mapping]] = ..., faps: _Optional[_Union[FapFrames, _Mapping]] = ..., error: _Optional[_Union[Error, _Mapping]] = ..., end: _Optional[_Union[End, _Mapping]] = ..., room_state: _Optional[_Union[RoomState, _Mapping]] = ..., presence: _Optional[_Union[Presence, _Mapping]] = ..., participant_audio: _Optional[_Union[ParticipantAudio, _Mapping]] = ..., participant_faps: _Optional[_Union[ParticipantFaps, _Mapping]] = ...) -> None: ...

class Hello(_message.Message):
    __slots__ = ("protocol_version", "model_id", "sample_rate", "encoding", "fap_rate", "fap_batch_ms")
    PROTOCOL_VERSION_FIELD_NUMBER: _ClassVar[int]
    MODEL_ID_FIELD_NUMBER: _ClassVar[int]
    SAMPLE_RATE_FIELD_NUMBER: _ClassVar[int]
    ENCODING_FIELD_NUMBER: _ClassVar[int]
    FAP_RATE_FIELD_NUMBER: _ClassVar[int]
    FAP_BATCH_MS_FIELD_NUMBER: _ClassVar[int]
    protocol_version: int
    model_id: str
    sample_rate: int
    encoding: SampleEncoding
    fap_rate: float
    fap_batch_ms: float
    def __init__(self, protocol_version: _Optional[int] = ..., model_id: _Optional[str] = ..., sample_rate: _Optional[int] = ..., encoding: _Optional[_Union[SampleEncoding, str]] = ..., fap_rate: _Optional[float] = ..., fap_batch_ms: _Optional[float] = ...) -> None: ...

class AudioChunk(_message.Message):
    __slots__ = ("sequence", "samples")
    SEQUENCE_FIELD_NUMBER: _ClassVar[int]
    SAMPLES_FIELD_NUMBER: _ClassVar[int]
    sequence: int
    samples: bytes
    def __init__(self, sequence: _Optional[int] = ..., samples: _Optional[bytes] = ...) -> None: ...

class End(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...

class Join(_message.Message):
    __slots__ = ("room", "display_name", "role")
    ROOM_FIELD_NUMBER: _ClassVar[int]
    DISPLAY_NAME_FIELD_NUMBER: _ClassVar[int]
    ROLE_FIELD_NUMBER: _ClassVar[int]
    room: str
    display_name: str
    role: Role
    def __init__(self, room: _Optional[str] = ..., display_name: _Optional[str] = ..., role: _Optional[_Union[Role, str]] = ...) -> None: ...

class Leave(_message.Message):
    __slots__ = ()
    def __init__(self) -> None: ...

class Mute(_message.Message):
    __slots__ = ("muted",)
    MUTED_FIELD_NUMBER: _ClassVar[int]
    muted: bool
    def __init__(self, muted: _Optional[bool] = ...) -> None: ...

class FapStream(_message.Message):
    __slots__ = ("fap_ids", "units", "quant_steps", "sample_rate", "frame_period_samples", "keyframe_interval")
    FAP_IDS_FIELD_NUMBER: _ClassVar[int]
    UNITS_FIELD_NUMBER: _ClassVar[int]
    QUANT_STEPS_FIELD_NUMBER: _ClassVar[int]
    SAMPLE_RATE_FIELD_NUMBER: _ClassVar[int]
    FRAME_PERIOD_SAMPLES_FIELD_NUMBER: _ClassVar[int]
    KEYFRAME_INTERVAL_FIELD_NUMBER: _ClassVar[int]
    fap_ids: _containers.RepeatedScalarFieldContainer[int]
    units: _containers.RepeatedScalarFieldContainer[FapUnit]
    quant_steps: _containers.RepeatedScalarFieldContainer[int]
    sample_rate: int
    frame_period_samples: int
    keyframe_interval: int
    def __init__(self, fap_ids: _Optional[_Iterable[int]] = ..., units: _Optional[_Iterable[_Union[FapUnit, str]]] = ..., quant_steps: _Optional[_Iterable[int]] = ..., sample_rate: _Optional[int] = ..., frame_period_samples: _Optional[int] = ..., keyframe_interval: _Optional[int] = ...) -> None: ...

class Ready(_message.Message):
    __slots__ = ("protocol_version", "model_id", "model_name", "sample_rate", "encoding", "feature_rate", "algorithmic_latency_samples", "faps", "max_audio_chunk_samples", "fap_batch_ms")
    PROTOCOL_VERSION_FIELD_NUMBER: _ClassVar[int]
    MODEL_ID_FIELD_NUMBER: _ClassVar[int]
    MODEL_NAME_FIELD_NUMBER: _ClassVar[int]
    SAMPLE_RATE_FIELD_NUMBER: _ClassVar[int]
    ENCODING_FIELD_NUMBER: _ClassVar[int]
    FEATURE_RATE_FIELD_NUMBER: _ClassVar[int]
    ALGORITHMIC_LATENCY_SAMPLES_FIELD_NUMBER: _ClassVar[int]
    FAPS_FIELD_NUMBER: _ClassVar[int]
    MAX_AUDIO_CHUNK_SAMPLES_FIELD_NUMBER: _ClassVar[int]
    FAP_BATCH_MS_FIELD_NUMBER: _ClassVar[int]
    protocol_version: int
    model_id: str
    model_name: str
    sample_rate: int
    encoding: SampleEncoding
    feature_rate: float
    algorithmic_latency_samples: int
    faps: FapStream
    max_audio_chunk_samples: int
    fap_batch_ms: float
    def __init__(self, protocol_version: _Optional[int] = ..., model_id: _Optional[str] = ..., model_name: _Optional[str] = ..., sample_rate: _Optional[int] = ..., encoding: _Optional[_Union[SampleEncoding, str]] = ..., feature_rate: _Optional[float] = ..., algorithmic_latency_samples: _Optional[int] = ..., faps: _Optional[_Union[FapStream, _Mapping]] = ..., max_audio_chunk_samples: _Optional[int] = ..., fap_batch_ms: _Optional[float] = ...) -> None: ...

class FapFrames(_message.Message):
    __slots__ = ("first_frame", "n_frames", "keyframe", "residuals")
    FIRST_FRAME_FIELD_NUMBER: _ClassVar[int]
    N_FRAMES_FIELD_NUMBER: _ClassVar[int]
    KEYFRAME_FIELD_NUMBER: _ClassVar[int]
    RESIDUALS_FIELD_NUMBER: _ClassVar[int]
    first_frame: int
    n_frames: int
    keyframe: _containers.RepeatedScalarFieldContainer[int]
    residuals: bytes
    def __init__(self, first_frame: _Optional[int] = ..., n_frames: _Optional[int] = ..., keyframe: _Optional[_Iterable[int]] = ..., residuals: _Optional[bytes] = ...) -> None: ...

class Error(_message.Message):
    __slots__ = ("code", "message")
    CODE_FIELD_NUMBER: _ClassVar[int]
    MESSAGE_FIELD_NUMBER: _ClassVar[int]
    code: ErrorCode
    message: str
    def __init__(self, code: _Optional[_Union[ErrorCode, str]] = ..., message: _Optional[str] = ...) -> None: ...

class Participant(_message.Message):
    __slots__ = ("id", "display_name", "role", "muted", "speaking", "model_id", "audio_sample_rate", "audio_encoding", "faps", "algorithmic_latency_samples", "fap_batch_ms")
    ID_FIELD_NUMBER: _ClassVar[int]
    DISPLAY_NAME_FIELD_NUMBER: _ClassVar[int]
    ROLE_FIELD_NUMBER: _ClassVar[int]
    MUTED_FIELD_NUMBER: _ClassVar[int]
    SPEAKING_FIELD_NUMBER: _ClassVar[int]
    MODEL_ID_FIELD_NUMBER: _ClassVar[int]
    AUDIO_SAMPLE_RATE_FIELD_NUMBER: _ClassVar[int]
    AUDIO_ENCODING_FIELD_NUMBER: _ClassVar[int]
    FAPS_FIELD_NUMBER: _ClassVar[int]
    ALGORITHMIC_LATENCY_SAMPLES_FIELD_NUMBER: _ClassVar[int]
    FAP_BATCH_MS_FIELD_NUMBER: _ClassVar[int]
    id: int
    display_name: str
    role: Role
    muted: bool
    speaking: bool
    model_id: str
    audio_sample_rate: int
    audio_encoding: SampleEncoding
    faps: FapStream
    algorithmic_latency_samples: int
    fap_batch_ms: float
    def __init__(self, id: _Optional[int] = ..., display_name: _Optional[str] = ..., role: _Optional[_Union[Role, str]] = ..., muted: _Optional[bool] = ..., speaking: _Optional[bool] = ..., model_id: _Optional[str] = ..., audio_sample_rate: _Optional[int] = ..., audio_encoding: _Optional[_Union[SampleEncoding, str]] = ..., faps: _Optional[_Union[FapStream, _Mapping]] = ..., algorithmic_latency_samples: _Optional[int] = ..., fap_batch_ms: _Optional[float] = ...) -> None: ...

class RoomState(_message.Message):
    __slots__ = ("room", "participant_id", "participants")
    ROOM_FIELD_NUMBER: _ClassVar[int]
    PARTICIPANT_ID_FIELD_NUMBER: _ClassVar[int]
    PARTICIPANTS_FIELD_NUMBER: _ClassVar[int]
    room: str
    participant_id: int
    participants: _containers.RepeatedCompositeFieldContainer[Participant]
    def __init__(self, room: _Optional[str] = ..., participant_id: _Optional[int] = ..., participants: _Optional[_Iterable[_Union[Participant, _Mapping]]] = ...) -> None: ...

class Presence(_message.Message):
    __slots__ = ("event", "participant")
    class Event(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
        __slots__ = ()
        EVENT_UNSPECIFIED: _ClassVar[Presence.Event]
        EVENT_JOINED: _ClassVar[Presence.Event]
        EVENT_LEFT: _ClassVar[Presence.Event]
        EVENT_UPDATED: _ClassVar[Presence.Event]
    EVENT_UNSPECIFIED: Presence.Event
    EVENT_JOINED: Presence.Event
    EVENT_LEFT: Presence.Event
    EVENT_UPDATED: Presence.Event
    EVENT_FIELD_NUMBER: _ClassVar[int]
    PARTICIPANT_FIELD_NUMBER: _ClassVar[int]
    event: Presence.Event
    participant: Participant
    def __init__(self, event: _Optional[_Union[Presence.Event, str]] = ..., participant: _Optional[_Union[Participant, _Mapping]] = ...) -> None: ...

class ParticipantAudio(_message.Message):
    __slots__ = ("participant", "audio", "first_sample")
    PARTICIPANT_FIELD_NUMBER: _ClassVar[int]
    AUDIO_FIELD_NUMBER: _ClassVar[int]
    FIRST_SAMPLE_FIELD_NUMBER: _ClassVar[int]
    participant: int
    audio: AudioChunk
    first_sample: int
    def __init__(self, participant: _Optional[int] = ..., audio: _Optional[_Union[AudioChunk, _Mapping]] = ..., first_sample: _Optional[int] = ...) -> None: ...

class ParticipantFaps(_message.Message):
    __slots__ = ("participant", "faps")
    PARTICIPANT_FIELD_NUMBER: _ClassVar[int]
    FAPS_FIELD_NUMBER: _ClassVar[int]
    participant: int
    faps: FapFrames
    def __init__(self, participant: _Optional[int] = ..., faps: _Optional[_Union[FapFrames, _Mapping]] = ...) -> None: ...
