"""The wire format of every deployment message: a fixed 108-byte header and raw little-endian bytes.

One message carries one array. Header (``struct`` format ``<4sBBBB16s16s24sqqi6I``, little-endian)::

    offset  size  field     meaning
         0     4  magic     b"SPM1"
         4     1  version   1
         5     1  kind      Kind: 1 observation, 2 action chunk, 3 consensus, 4 hello, 5 stop, 6 report
         6     1  dtype     1 float32, 2 float64, 3 uint8, 4 int64, 5 int32
         7     1  ndim      0..6
         8    16  sender    UTF-8 name, NUL-padded ("sim", "arm0", ...)
        24    16  receiver  UTF-8 name, NUL-padded
        40    24  key       UTF-8 array name, NUL-padded ("ego/eef", "h_con", "action", ...)
        64     8  episode   int64: the episode's seed
        72     8  step      int64: control step (-1: none)
        80     4  round     int32: SL round (-1: none)
        84    24  shape     6 x uint32, unused dims 0
       108     -  payload   prod(shape) * itemsize bytes, C order, little-endian

Nothing is pickled: :func:`decode` reads the header with ``struct`` and the payload with
``numpy.frombuffer`` and refuses (``MessageError``) a wrong magic or version, an unknown kind or
dtype, a name that is not UTF-8, or a payload whose length does not match the shape. Messages
that travel together (one agent's observation keys, an action chunk and its timings) form a
*packet*, sent as one ZeroMQ multipart message, one frame per message.
"""

from __future__ import annotations

import dataclasses
import enum
import struct

import numpy as np

__all__ = ["HEADER", "Kind", "Message", "MessageError", "decode", "encode"]

MAGIC, VERSION, MAX_NDIM = b"SPM1", 1, 6
HEADER = struct.Struct("<4sBBBB16s16s24sqqi6I")
assert HEADER.size == 108
#: dtype code -> little-endian numpy dtype
DTYPES = {1: np.dtype("<f4"), 2: np.dtype("<f8"), 3: np.dtype("u1"), 4: np.dtype("<i8"), 5: np.dtype("<i4")}
_CODES = {dtype: code for code, dtype in DTYPES.items()}


class MessageError(ValueError):
    """A frame that is not a well-formed message."""


class Kind(enum.IntEnum):
    OBSERVATION = 1  # simulator -> agent: one key of the agent's own observation at a control step
    CHUNK = 2  # agent -> simulator: its action chunk (and timings) planned at a control step
    CONSENSUS = 3  # agent -> graph neighbour: its consensus embedding h_con at (step, round)
    HELLO = 4  # agent -> simulator: ready (connected to its neighbours)
    STOP = 5  # simulator -> agent: finish; the agent answers with a REPORT
    REPORT = 6  # agent -> simulator: its message counters


@dataclasses.dataclass(frozen=True)
class Message:
    kind: Kind
    sender: str
    receiver: str
    key: str
    array: np.ndarray
    episode: int = 0
    step: int = -1
    round: int = -1

    @property
    def nbytes(self) -> int:
        return HEADER.size + self.array.nbytes


def _name(text: str, size: int, what: str) -> bytes:
    raw = text.encode("utf-8")
    if len(raw) > size or b"\0" in raw:
        raise MessageError(f"message {what} {text!r} must be at most {size} UTF-8 bytes without NUL")
    return raw


def encode(message: Message) -> bytes:
    """Header + payload of ``message`` (its array converted to the little-endian dtype of its code)."""
    array = np.asarray(message.array)
    dtype = array.dtype.newbyteorder("<")
    if dtype not in _CODES:
        raise MessageError(f"message {message.key!r}: dtype {array.dtype} cannot be sent (one of {sorted(map(str, _CODES))})")
    if array.ndim > MAX_NDIM:
        raise MessageError(f"message {message.key!r}: {array.ndim} dims, at most {MAX_NDIM}")
    shape = tuple(array.shape) + (0,) * (MAX_NDIM - array.ndim)
    header = HEADER.pack(MAGIC, VERSION, int(message.kind), _CODES[dtype], array.ndim,
                         _name(message.sender, 16, "sender"), _name(message.receiver, 16, "receiver"),
                         _name(message.key, 24, "key"), int(message.episode), int(message.step), int(message.round), *shape)
    return header + np.ascontiguousarray(array, dtype=dtype).tobytes()


def _text(raw: bytes, what: str) -> str:
    try:
        return raw.rstrip(b"\0").decode("utf-8")
    except UnicodeDecodeError:
        raise MessageError(f"message {what} is not UTF-8") from None


def decode(frame: bytes) -> Message:
    """The message in ``frame`` (:func:`encode`'s output); :class:`MessageError` if malformed."""
    frame = bytes(frame)
    if len(frame) < HEADER.size:
        raise MessageError(f"frame of {len(frame)} bytes is shorter than the {HEADER.size}-byte header")
    magic, version, kind, code, ndim, sender, receiver, key, episode, step, rnd, *shape = HEADER.unpack_from(frame)
    if magic != MAGIC or version != VERSION:
        raise MessageError(f"frame is not a sheafpolicy message (magic {magic!r}, version {version})")
    if kind not in Kind._value2member_map_:
        raise MessageError(f"unknown message kind {kind}")
    if code not in DTYPES:
        raise MessageError(f"unknown dtype code {code}")
    if ndim > MAX_NDIM or any(shape[ndim:]):
        raise MessageError(f"bad shape {shape} for ndim {ndim}")
    dims = tuple(shape[:ndim])
    dtype = DTYPES[code]
    expected = int(np.prod(dims, dtype=np.int64)) * dtype.itemsize
    if len(frame) - HEADER.size != expected:
        raise MessageError(f"payload of {len(frame) - HEADER.size} bytes, shape {dims} of {dtype} needs {expected}")
    array = np.frombuffer(frame, dtype=dtype, offset=HEADER.size).reshape(dims)
    return Message(Kind(kind), _text(sender, "sender"), _text(receiver, "receiver"), _text(key, "key"), array,
                   episode, step, rnd)
