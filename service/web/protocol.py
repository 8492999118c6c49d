"""The ``/v1`` WebSocket and HTTP protocol: message models, the binary frame header, codes.

The same pydantic models validate what the server receives, build what it sends, and generate
the JSON schemas in ``docs/protocol.md`` (``python -m service.web.protocol`` prints them). This
module imports pydantic and the standard library only, so the sample client can share it
without pulling in FastAPI.

Wire summary
------------
client → server
    1. one text message: :class:`Hello` (JSON);
    2. binary messages: a 16-byte :data:`FRAME_HEADER` (``seq``, ``flags``, ``timestamp_ms``,
       little endian) followed by the encoded image;
    3. optional text control messages: :class:`Control` (``{"type": "end"}``, ``"reset"``).
server → client
    1. :class:`Ready` (text), then the FBA stream header as one binary message (when FBA is
       requested and the session is not a resume);
    2. per processed frame: :class:`FrameReply` (text), then its FBA chunk (binary, exactly
       ``fba_bytes`` long, only when ``fba_bytes > 0``);
    3. :class:`ErrorReply` (text) for a frame or message that was refused; the session goes on;
    4. :class:`CalibrationReply` (text) whenever the tracker's person calibration changes;
    5. on close: :class:`EndReply` (text), then the FBA end chunk (binary), then close 1000.
"""

from __future__ import annotations

import json
import struct
from enum import IntEnum, StrEnum
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field

__all__ = [
    "PROTOCOL_VERSION",
    "FRAME_HEADER",
    "FRAME_HEADER_BYTES",
    "FrameFlag",
    "CloseCode",
    "ErrorCode",
    "FrameEncoding",
    "Mode",
    "FrameFormat",
    "Outputs",
    "FbaOptions",
    "ResumeState",
    "Hello",
    "Control",
    "Ready",
    "FrameReply",
    "ErrorReply",
    "CalibrationReply",
    "EndReply",
    "UploadProgress",
    "UploadDone",
    "ROOM_PATTERN",
    "Watch",
    "RoomState",
    "RoomPublisher",
    "RoomSnapshot",
    "RoomFrame",
    "RoomEnd",
    "pack_frame",
    "unpack_frame",
    "schemas",
]

#: Version number carried in :class:`Hello` and :class:`Ready`; the path is ``/v1/...``.
PROTOCOL_VERSION = 1

#: Binary frame header: ``seq`` (uint32), ``flags`` (uint32), ``timestamp_ms`` (int64), little
#: endian. From a browser: ``DataView.setUint32(0, seq, true)``, ``setUint32(4, flags, true)``,
#: ``setBigInt64(8, BigInt(ts), true)``.
FRAME_HEADER = struct.Struct("<IIq")
FRAME_HEADER_BYTES = FRAME_HEADER.size  # 16


class FrameFlag(IntEnum):
    """Bits of the frame header's ``flags`` word."""

    RESET = 1  # reset the tracker before this frame (new shot, new person)
    INTRA = 2  # code this frame's FBA chunk as an intra frame


class CloseCode(IntEnum):
    """WebSocket close codes the server uses (RFC 6455 range 1000-1015, private 4000-4999)."""

    NORMAL = 1000  # the session ended (client sent ``end``, or ``max_frames`` was reached)
    SERVICE_RESTART = 1012  # sent by uvicorn on shutdown (SIGTERM); resume on another replica
    MESSAGE_TOO_BIG = 1009  # a message exceeded ``max_message_bytes`` (the socket cannot go on)
    INTERNAL_ERROR = 1011  # a bug in the server; the session's state is gone
    TRY_AGAIN_LATER = 1013  # the server has ``max_sessions`` sessions already
    BAD_HELLO = 4000  # the first message was not a valid hello (reason says which field)
    UNAUTHORIZED = 4001  # the API key is missing or not accepted
    UNSUPPORTED_VERSION = 4002  # hello.protocol is not a version this server speaks
    FRAME_BEFORE_HELLO = 4003  # a binary message came before the hello
    IDLE_TIMEOUT = 4008  # nothing received for ``idle_timeout_s``
    NOT_READING = 4009  # the client did not read replies for ``send_timeout_s``
    ROOM_BUSY = 4010  # hello.room already has a publisher


class ErrorCode(StrEnum):
    """``code`` of an :class:`ErrorReply`; the session goes on after each of these."""

    EMPTY_MESSAGE = "empty_message"  # a binary message shorter than the frame header
    EXPECTED_BINARY = "expected_binary"  # a text message that is not a control message
    BAD_HEADER = "bad_header"  # the image's own header is missing or not the hello's encoding
    TOO_MANY_PIXELS = "too_many_pixels"  # the image header claims more than ``max_pixels``
    TOO_COMPLEX = "too_complex"  # decoding it would cost more than the per-frame bound
    WRONG_SIZE = "wrong_size"  # raw frame of the wrong byte count, or dims differ from hello
    UNDECODABLE = "undecodable"  # the codec could not decode the image (corrupt, truncated)
    TIMESTAMP_BACKWARDS = "timestamp_backwards"  # timestamp_ms not above the previous frame's
    BAD_FRAME = "bad_frame"  # the tracker refused the image for another reason


class FrameEncoding(StrEnum):
    """How the image after the frame header is encoded."""

    JPEG = "jpeg"
    PNG = "png"
    GREY = "grey"  # raw uint8, H*W bytes, row major
    BGR = "bgr"  # raw uint8, H*W*3 bytes, row major, B G R


class Mode(StrEnum):
    """Flow policy of a session."""

    LIVE = "live"  # keep only the newest waiting frame; count what was dropped
    LOSSLESS = "lossless"  # process every frame in order; a full buffer stops reading


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class FrameFormat(_Model):
    """Encoding and size of the frames of a session."""

    encoding: FrameEncoding = Field(description="Image encoding of every binary frame.")
    width: int | None = Field(
        default=None,
        ge=1,
        le=65535,
        description="Pixels; required for grey/bgr, checked for jpeg/png when given.",
    )
    height: int | None = Field(
        default=None,
        ge=1,
        le=65535,
        description="Pixels; required for grey/bgr, checked for jpeg/png when given.",
    )


class Outputs(_Model):
    """What the server sends back for each frame."""

    json_params: bool = Field(
        default=True,
        alias="json",
        description="Pose, action units, FAPs, fit error and iterations in each FrameReply.",
    )
    fba: bool = Field(default=True, description="MPEG-4 FBA bitstream chunks (binary messages).")
    fap: bool = Field(default=False, description="FAP values in each FrameReply (for .fap files).")
    points: bool = Field(default=False, description="The 113 projected mesh points, pixels.")
    landmarks: bool = Field(
        default=False,
        description="The face read out as the 68 iBUG/300-W points (0-based pixels, iBUG order).",
    )

    model_config = ConfigDict(extra="forbid", frozen=True, populate_by_name=True)


class FbaOptions(_Model):
    """Options of the session's MPEG-4 FBA encoder."""

    intra_period: int | None = Field(
        default=None,
        ge=1,
        le=100000,
        description="Most frames between intra frames (default: the encoder's).",
    )
    fap_quant: int | None = Field(
        default=None,
        ge=0,
        le=31,
        description="FAP quantiser scale 0-31 (0: lossless; default: the encoder's).",
    )
    mask: list[int] | None = Field(
        default=None,
        description="FAP numbers (1-68) to send; default: every FAP the tracker moves.",
    )


class ResumeState(_Model):
    """What a client carries to resume a dropped session on any replica.

    The server sends it in every :class:`FrameReply` (``resume``); the client passes the last
    one back in the next hello. The server then sends no stream header (the client's file
    already has one) and codes the first frame intra, so the appended ``.fba`` stays valid.
    """

    session_id: str = Field(description="Id of the session being resumed.")
    n_frames: int = Field(ge=0, description="Frames processed so far.")
    n_dropped: int = Field(ge=0, description="Frames dropped so far.")
    last_seq: int = Field(ge=-1, description="seq of the last processed frame (-1: none).")
    last_timestamp_ms: int | None = Field(default=None, description="Timestamp of that frame.")
    fba_t0_ms: int | None = Field(
        default=None, description="Stream clock: the timestamp_ms that is time 0 of the FBA stream."
    )
    fba_next_pts_ms: float | None = Field(
        default=None,
        ge=0,
        description="Stream clock: the decoder time (ms) of the next frame slot after that frame.",
    )


#: A room name: 1-64 of ``[A-Za-z0-9_-]``.
ROOM_PATTERN = r"^[A-Za-z0-9_-]{1,64}$"
RoomName = Annotated[str, Field(pattern=ROOM_PATTERN)]


class Hello(_Model):
    """First message of a session (text, JSON). Unknown fields are refused (close 4000)."""

    type: Literal["hello"] = "hello"
    protocol: int = Field(default=PROTOCOL_VERSION, description="Protocol version (1).")
    api_key: str | None = Field(default=None, description="Required when the server has keys.")
    frame: FrameFormat
    fps: float = Field(default=25.0, gt=0, le=240, description="Frame rate of the source.")
    mode: Mode = Mode.LIVE
    outputs: Outputs = Field(default_factory=Outputs)
    fba: FbaOptions = Field(default_factory=FbaOptions)
    calibration: dict[str, Any] | None = Field(
        default=None, description="A saved person calibration (from CalibrationReply)."
    )
    resume: ResumeState | None = Field(default=None, description="Resume a dropped session.")
    room: RoomName | None = Field(
        default=None,
        description="Publish this session's FBA stream to the room (watchers: /v1/rooms/{room}).",
    )


class Control(_Model):
    """A text control message after the hello."""

    type: Literal["end", "reset"] = Field(
        description="``end``: finish (lossless: after every queued frame) and close; "
        "``reset``: forget the face and re-detect."
    )


class Ready(_Model):
    """The server's answer to a valid hello."""

    type: Literal["ready"] = "ready"
    protocol: int = PROTOCOL_VERSION
    session_id: str
    mode: Mode
    resumed: bool
    fba_header_bytes: int = Field(description="Length of the binary header chunk that follows.")
    max_message_bytes: int
    max_pixels: int
    max_fps: float
    max_queue: int = Field(description="Lossless mode: frames buffered before reading stops.")
    idle_timeout_s: float


class FrameReply(_Model):
    """Result of one processed frame."""

    type: Literal["frame"] = "frame"
    seq: int
    timestamp_ms: int
    status: str = Field(description="detecting | tracking | recovering | lost")
    pose: dict[str, float] | None = None
    action_units: dict[str, float] | None = None
    faps: dict[str, int] | None = Field(default=None, description="FAP number → value in FAPU.")
    error: float | None = Field(default=None, description="Fit error (larger is worse).")
    n_iters: int | None = None
    converged: bool | None = None
    points: list[list[float]] | None = None
    landmarks: list[list[float]] | None = Field(
        default=None, description="68 iBUG points [x, y] (pixels), with outputs.landmarks."
    )
    track_ms: float = Field(description="Decode + track + encode time, milliseconds.")
    latency_ms: float = Field(description="Frame received → reply queued, milliseconds.")
    n_dropped: int = Field(description="Frames dropped in this session so far (live mode).")
    fba_bytes: int = Field(description="Length of the binary FBA chunk that follows (0: none).")
    fba_tail: str = Field(
        default="",
        description="Hex of the one byte that closes the stream after this chunk (the "
        "encoder's pending bits + stuffing); append it before a resumed stream or the end code.",
    )
    intra: bool = Field(description="The FBA chunk is an intra frame.")
    resume: ResumeState


class ErrorReply(_Model):
    """A refused frame or message; the session goes on."""

    type: Literal["error"] = "error"
    code: ErrorCode
    message: str
    seq: int | None = None


class CalibrationReply(_Model):
    """The tracker's person calibration; save it and pass it in a later hello."""

    type: Literal["calibration"] = "calibration"
    calibration: dict[str, Any]


class EndReply(_Model):
    """Last message before close 1000; the FBA end chunk follows (binary)."""

    type: Literal["end"] = "end"
    n_frames: int
    n_dropped: int
    n_errors: int
    fba_bytes: int


class UploadProgress(_Model):
    """NDJSON line of ``POST /v1/track/file``: frames processed so far."""

    type: Literal["progress"] = "progress"
    n_done: int
    n_total: int | None = Field(description="Frames in the upload when known.")


class UploadDone(_Model):
    """Last NDJSON line of ``POST /v1/track/file``."""

    type: Literal["done"] = "done"
    n_frames: int
    fps: float
    fba_base64: str = Field(description="The whole .fba file, base64.")
    calibration: dict[str, Any] | None = None


class Watch(_Model):
    """First message of a watcher on ``/v1/rooms/{room}`` (text, JSON)."""

    type: Literal["watch"] = "watch"
    protocol: int = Field(default=PROTOCOL_VERSION, description="Protocol version (1).")
    api_key: str | None = Field(default=None, description="Required when the server has keys.")


class RoomState(_Model):
    """Sent to a watcher right after its watch message."""

    type: Literal["room"] = "room"
    room: str
    state: Literal["waiting", "live"] = Field(
        description="``live``: a publisher is streaming (its ``publisher`` message follows)."
    )


class RoomPublisher(_Model):
    """A publisher is live in the room; the FBA stream header follows (binary)."""

    type: Literal["publisher"] = "publisher"
    room: str
    session_id: str
    fps: float = Field(description="The stream's frame rate (the publisher's hello).")
    fapu: dict[str, float] = Field(
        description="FAPU of the publisher's neutral face (IRISD, ES, ENS, MNS, MW in CANDIDE-3 "
        "model units; AU in radians)."
    )
    fba_header_bytes: int = Field(description="Length of the binary header that follows.")


class RoomSnapshot(_Model):
    """One JPEG frame of the publisher while tracking, with the mesh on it (sent once)."""

    type: Literal["snapshot"] = "snapshot"
    jpeg_base64: str
    width: int
    height: int
    points: list[list[float]] = Field(
        description="The 113 CANDIDE-3 vertices projected into the image, pixels (x, y)."
    )


class RoomFrame(_Model):
    """One frame of the publisher; its FBA chunk follows (binary, ``fba_bytes`` long)."""

    type: Literal["frame"] = "frame"
    seq: int
    timestamp_ms: int
    status: str
    fba_bytes: int
    intra: bool = Field(description="The chunk starts with an intra plane.")
    fba_tail: str = Field(
        description="Hex of the byte that closes the watcher's stream after this chunk "
        "(as FrameReply.fba_tail): decode a frame as soon as its chunk is in."
    )


class RoomEnd(_Model):
    """The publisher left; the FBA end chunk follows (binary), then close 1000."""

    type: Literal["end"] = "end"
    room: str
    fba_bytes: int
    n_dropped: int = Field(
        default=0, description="Frames this watcher missed because it read too slowly."
    )


def pack_frame(seq: int, timestamp_ms: int, payload: bytes, flags: int = 0) -> bytes:
    """Build one binary frame message.

    Parameters
    ----------
    seq : int
        Frame number chosen by the client, 0 to 2**32 - 1 (echoed in the reply).
    timestamp_ms : int
        Capture time of the frame in milliseconds; must increase within a session.
    payload : bytes
        The encoded image.
    flags : int
        OR of :class:`FrameFlag` bits.

    Returns
    -------
    bytes
        ``FRAME_HEADER + payload``.
    """
    return FRAME_HEADER.pack(seq, flags, timestamp_ms) + payload


def unpack_frame(message: bytes) -> tuple[int, int, int, memoryview]:
    """Split a binary frame message into ``(seq, flags, timestamp_ms, payload)``.

    Raises
    ------
    ValueError
        The message is shorter than the header.
    """
    if len(message) < FRAME_HEADER_BYTES:
        raise ValueError(
            f"binary message of {len(message)} bytes is shorter than the "
            f"{FRAME_HEADER_BYTES}-byte frame header"
        )
    seq, flags, ts = FRAME_HEADER.unpack_from(message)
    return seq, flags, ts, memoryview(message)[FRAME_HEADER_BYTES:]


Message = Annotated[
    Ready | FrameReply | ErrorReply | CalibrationReply | EndReply, Field(discriminator="type")
]


def schemas() -> dict[str, dict[str, Any]]:
    """JSON schemas of every message, keyed by model name (for ``docs/protocol.md``)."""
    models: list[type[BaseModel]] = [
        Hello,
        Control,
        Ready,
        FrameReply,
        ErrorReply,
        CalibrationReply,
        EndReply,
        UploadProgress,
        UploadDone,
        Watch,
        RoomState,
        RoomPublisher,
        RoomSnapshot,
        RoomFrame,
        RoomEnd,
    ]
    return {m.__name__: m.model_json_schema(by_alias=True) for m in models}


SCHEMA_BEGIN = "<!-- schemas: generated by `python -m service.web.protocol --write` -->"
SCHEMA_END = "<!-- end of generated schemas -->"


def schemas_markdown() -> str:
    """Render the generated schema section of ``docs/protocol.md`` (between the markers)."""
    parts = [SCHEMA_BEGIN, ""]
    for name, schema in schemas().items():
        parts += [f"### {name}", "", "```json", json.dumps(schema, indent=2), "```", ""]
    parts.append(SCHEMA_END)
    return "\n".join(parts)


def _write_docs(path: str) -> None:
    from pathlib import Path

    doc = Path(path)
    text = doc.read_text()
    head, _, rest = text.partition(SCHEMA_BEGIN)
    _, _, tail = rest.partition(SCHEMA_END)
    doc.write_text(head + schemas_markdown() + tail)


if __name__ == "__main__":  # pragma: no cover - documentation helper
    import sys

    if "--write" in sys.argv:
        _write_docs("docs/protocol.md")
    else:
        print(json.dumps(schemas(), indent=2))
