"""The wire codec of the data streams: one batch = a fixed header and packed rows, in CDR.

Every data stream (``imu``, ``encoder``, ``reference``, ``attitude/<variant>``,
``error/<variant>``) travels as a *batch*: the samples of one stream and one source, 1 …
:data:`~triax.schemas.base.MAX_BATCH` of them, encoded as a ROS 2 message in CDR (XCDR1,
little endian, the 4-byte encapsulation header first) — the bytes Zenoh carries, the recorder
writes into MCAP (schema encoding ``ros2msg``, message encoding ``cdr``: Foxglove opens them
natively, ``mcap-ros2-support`` and ``rosbags`` decode them) and what ROS 2's ``rmw_zenoh``
carries. docs/schemas.md, "The wire codec", says why (measured against JSON and the rest).

The layout is **generated from the pydantic model** of the sample (``schemas/imu.py`` …), its
one declaration: :func:`layout` reads each field's type, bounds (``ge``/``le``), fixed length
and NaN rule and makes

- the ``.msg`` definitions (:attr:`Layout.msg`): ``triax_msgs/msg/<Name>Batch`` with the header
  (``schema``, ``version``, ``rig``, ``run_id``, ``session_id``, ``seq_first``, ``seq_last``,
  ``count``, then the stream's shared strings such as an estimate's ``variant``) and
  ``triax_msgs/<Name>Row[] samples``; a row is the sample's other fields, ordered by alignment
  so that it has no padding inside and a numpy structured dtype reads it as it is;
- the checks: per dtype group (float64, uint64, int64, …) one vectorised comparison against
  the declared bounds for the whole batch; floats must be finite except where the model
  allows NaN (``float | None``: NaN is None; an ImuSample vector whose ``missing`` bit is set,
  ``NOT_MEASURED``).

:func:`decode` checks a payload once, at receipt, and gives :class:`Columns` — numpy views of
the payload, no per-sample Python. :func:`encode` packs columns a producer computed (trusted:
not checked again). A payload that is not a valid batch raises :class:`WireError` (a
``ValueError``): counted as invalid by whoever received it.
"""

from __future__ import annotations

import functools
import re
import struct
import types
import typing
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from annotated_types import Ge, Le
from triax.schemas.base import MAX_BATCH, MAX_NAME_LEN, MAX_PAYLOAD_BYTES, Message

#: CDR encapsulation: plain CDR, little endian (what ROS 2 writes on little-endian hosts).
CDR_LE = b"\x00\x01\x00\x00"
PACKAGE = "triax_msgs"
#: The header's fields, in order (every batch begins with them).
HEADER = ("schema", "version", "rig", "run_id", "session_id", "seq_first", "seq_last", "count")
_MAX_F64 = np.finfo(np.float64).max
_NAME = re.compile(r"^[A-Za-z0-9_.\-]{1,64}$")
_ID = re.compile(r"^[A-Za-z0-9_.\-]{0,64}$")
_LABEL_MAX = MAX_NAME_LEN
_MAX_STRINGS_SEEN = 4096  # strings already checked (names repeat on every batch)


class WireError(ValueError):
    """A payload that is not a valid batch of its schema."""


# ---- the layout, from the model -------------------------------------------------------------
@dataclass(frozen=True)
class Column:
    """One field of a row."""

    name: str
    dtype: str  #: numpy: f8, u8, i8, u4, u2, u1, b1 (bool, one byte)
    width: int  #: 1, or a fixed length (a vector)
    lo: float | int | None
    hi: float | int | None
    nullable: bool = False  #: float | None: NaN means None
    default: Any = None
    required: bool = True

    @property
    def ros_type(self) -> str:
        base = _ROS[self.dtype]
        return f"{base}[{self.width}]" if self.width > 1 else base


_ROS = {"f8": "float64", "u8": "uint64", "i8": "int64", "u4": "uint32", "u2": "uint16",
        "u1": "uint8", "b1": "bool"}
_SIZE = {"f8": 8, "u8": 8, "i8": 8, "u4": 4, "u2": 2, "u1": 1, "b1": 1}
_ORDER = ("f8", "u8", "i8", "u4", "u2", "u1", "b1")  # alignment descending: no padding inside


def _bounds(metadata) -> tuple[Any, Any]:
    """The ``ge``/``le`` a field (or a tuple's element) declares."""
    lo = hi = None
    for m in metadata:
        if isinstance(m, Ge):
            lo = m.ge
        elif isinstance(m, Le):
            hi = m.le
        elif getattr(m, "metadata", None):
            inner = _bounds(m.metadata)
            lo = inner[0] if inner[0] is not None else lo
            hi = inner[1] if inner[1] is not None else hi
    return lo, hi


def _int_dtype(lo, hi) -> str:
    if lo is None or hi is None:
        raise TypeError("an integer field on the wire needs declared bounds (ge, le)")
    if lo < 0:
        return "i8"
    for dt, top in (("u1", 0xFF), ("u2", 0xFFFF), ("u4", 0xFFFFFFFF)):
        if hi <= top:
            return dt
    return "u8"


def _column(name: str, info) -> Column:
    ann, meta = info.annotation, list(info.metadata)
    nullable = False
    width = 1
    if typing.get_origin(ann) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(ann) if a is not type(None)]
        nullable = len(args) == 1 and args[0] is float
        if not nullable:
            raise TypeError(f"{name}: only float | None may be optional on the wire")
        ann = float
    if typing.get_origin(ann) is tuple:
        args = typing.get_args(ann)
        width = len(args)
        elem = args[0]
        if typing.get_origin(elem) is typing.Annotated:
            elem, *more = typing.get_args(elem)
            meta += more
        ann = elem
    lo, hi = _bounds(meta)
    if ann is float:
        dtype = "f8"
    elif ann is bool:
        dtype, lo, hi = "b1", 0, 1
    elif ann is int:
        dtype = _int_dtype(lo, hi)
    else:
        raise TypeError(f"{name}: {ann} has no wire form")
    required = info.is_required()
    return Column(name, dtype, width, lo, hi, nullable,
                  None if required else info.get_default(call_default_factory=True), required)


@dataclass(frozen=True)
class Layout:
    """The wire form of one sample schema's batch (see the module)."""

    sample: type[Message]
    schema: str  #: the batch's SCHEMA_NAME, e.g. triax.ImuBatch
    version: int
    ros_name: str  #: triax_msgs/msg/ImuBatch
    shared: tuple[str, ...]  #: header strings beyond rig and source
    columns: tuple[Column, ...]
    not_measured: tuple[tuple[str, int], ...]  #: (vector, bit of the mask field)
    mask_field: str | None
    dtype: np.dtype  #: one row
    msg: str  #: the ros2msg schema text (the batch, then its row type)

    @functools.cached_property
    def by_name(self) -> dict[str, Column]:
        return {c.name: c for c in self.columns}

    @functools.cached_property
    def words(self) -> _WordCheck:
        """The check of every bound at once: a row as 64-bit words (see :class:`_WordCheck`)."""
        return _word_check(self)

    @functools.cached_property
    def vectors(self) -> list[tuple[str, int]]:
        return list(self.not_measured)


_ALL = 0xFFFF_FFFF_FFFF_FFFF
_NOSIGN = 0x7FFF_FFFF_FFFF_FFFF
_MAX_FINITE_BITS = 0x7FEF_FFFF_FFFF_FFFF
_INF_BITS = 0x7FF0_0000_0000_0000


def _bits(x: float) -> int:
    return struct.unpack("<Q", struct.pack("<d", x))[0]


@dataclass(frozen=True)
class _WordCheck:
    """Every declared bound of a row as one test per 64-bit word ``w`` of it:
    ``(w & mask) + add <= limit`` (unsigned, wrapping) — a finite float: its bits without the
    sign ≤ the largest finite; a float in [−a, a]: ≤ a's bits; in [0, b]: its bits (sign
    included) ≤ b's; a nullable float (NaN: none): not infinity; an unsigned integer ≤ its
    bound; a signed one in [−a, a]: + a ≤ 2a; fields smaller than a word (bounds 2ᵏ − 1):
    no bit above their bound set. Row padding is not looked at. Fields whose bounds fit none
    of these are checked apart (``irregular``)."""

    mask: np.ndarray
    add: np.ndarray
    limit: np.ndarray
    names: tuple[str, ...]  #: the field in each word (for the error text)
    irregular: tuple[Column, ...]


def _word_check(lay: Layout) -> _WordCheck:
    nwords = lay.dtype.itemsize // 8
    mask = [0] * nwords
    add = [0] * nwords
    limit = [0] * nwords
    names = ["padding"] * nwords
    irregular = []
    for c in lay.columns:
        base = lay.dtype.fields[c.name][1]
        size = _SIZE[c.dtype]
        for e in range(c.width):
            off = base + e * size
            w, shift = divmod(off, 8)
            names[w] = c.name if names[w] == "padding" else f"{names[w]}/{c.name}"
            rule = _word_rule(c)
            if rule is None:
                irregular.append(c)
                break
            if size == 8:
                mask[w], add[w], limit[w] = rule
            else:  # disallowed bits of a small field: none may be set
                mask[w] |= rule[0] << (8 * shift)
    return _WordCheck(np.array(mask, dtype=np.uint64), np.array(add, dtype=np.uint64),
                      np.array(limit, dtype=np.uint64), tuple(names), tuple(irregular))


def _word_rule(c: Column) -> tuple[int, int, int] | None:
    lo, hi = c.lo, c.hi
    if c.dtype == "f8":
        if c.nullable and lo is None and hi is None:
            return _NOSIGN, (_ALL - _INF_BITS) & _ALL, _ALL - 1  # ≠ infinity, wrapping
        if c.nullable:
            return None
        if lo is None and hi is None:
            return _NOSIGN, 0, _MAX_FINITE_BITS
        if lo is not None and hi is not None and lo == -hi:
            return _NOSIGN, 0, _bits(float(hi))
        if lo == 0 and hi is not None:
            return _ALL, 0, _bits(float(hi))
        return None
    if c.dtype == "u8":
        return (_ALL, 0, int(hi)) if lo == 0 else None
    if c.dtype == "i8":
        return (_ALL, int(hi), 2 * int(hi)) if lo == -hi else None
    top = (1 << (8 * _SIZE[c.dtype])) - 1
    if lo != 0 or (int(hi) + 1) & int(hi) or hi > top:
        return None  # only 0 … 2ᵏ − 1 is a bit test
    return top & ~int(hi), 0, 0


def _f(v, default: float) -> float:
    return default if v is None else float(v)


def _row_dtype(columns) -> np.dtype:
    names, formats, offsets = [], [], []
    off = 0
    for c in columns:
        base = "u1" if c.dtype == "b1" else c.dtype
        names.append(c.name)
        formats.append((np.dtype("<" + base), (c.width,)) if c.width > 1 else
                       np.dtype("<" + base))
        offsets.append(off)
        off += _SIZE[c.dtype] * c.width
    align = max(_SIZE[c.dtype] for c in columns)
    size = -(-off // align) * align
    return np.dtype({"names": names, "formats": formats, "offsets": offsets,
                     "itemsize": size})


def _msg_text(ros_name: str, row_name: str, shared: tuple[str, ...], columns,
              sample: type[Message]) -> str:
    short = ros_name.rsplit("/", 1)[-1]
    lines = [f"# {short}: samples of {sample.SCHEMA_NAME} in one message (generated from the "
             f"pydantic model {sample.__module__}.{sample.__name__}; docs/schemas.md)",
             "string schema", "uint32 version", "string rig", "string run_id",
             "string session_id", "uint64 seq_first", "uint64 seq_last", "uint32 count"]
    lines += [f"string {s}" for s in shared]
    lines.append(f"{PACKAGE}/{row_name}[] samples")
    text = "\n".join(lines) + "\n"
    row = [f"# one {sample.SCHEMA_NAME}; bounds as the model declares them"]
    for c in columns:
        bounds = ""
        if c.lo is not None or c.hi is not None:
            bounds = f"  # {c.lo if c.lo is not None else ''}..{c.hi if c.hi is not None else ''}"
        if c.nullable:
            bounds = "  # NaN: none"
        row.append(f"{c.ros_type} {c.name}{bounds}")
    return text + "=" * 80 + f"\nMSG: {PACKAGE}/{row_name}\n" + "\n".join(row) + "\n"


@functools.cache
def layout(sample: type[Message]) -> Layout:
    """The wire layout of ``sample``'s batch (``sample.BATCH`` names it and says which fields
    it carries once)."""
    batch = sample.BATCH
    if batch is None:
        raise TypeError(f"{sample.__name__} has no batch form")
    shared = tuple(s for s in batch.SHARED if s not in ("rig", "run_id", "session_id"))
    fields = sample.model_fields
    cols = [_column(name, fields[name]) for name in batch.COLUMNS]
    nm = tuple(getattr(sample, "NOT_MEASURED", ()))
    # alignment descending (no padding inside a row); among the floats the nullable ones
    # last (checked apart); else declaration order
    cols.sort(key=lambda c: (_ORDER.index(c.dtype), c.nullable))
    short = batch.SCHEMA_NAME.rsplit(".", 1)[-1]
    row_name = short.removesuffix("Batch") + "Row"
    ros_name = f"{PACKAGE}/msg/{short}"
    return Layout(sample, batch.SCHEMA_NAME, batch.SCHEMA_VERSION, ros_name, shared,
                  tuple(cols), nm, getattr(sample, "NOT_MEASURED_MASK", None),
                  _row_dtype(cols), _msg_text(ros_name, row_name, shared, cols, sample))


# ---- columns ----------------------------------------------------------------------------------
class Columns:
    """A batch as numpy columns: ``rig``, ``run_id``, ``session_id``, the shared strings
    (``variant`` …) and one array per field (``seq`` (n,), ``gyr_rad_s`` (n, 3) …), by
    attribute. Decoded ones are read-only views of the payload. ``sample`` is the message
    schema. :meth:`messages` gives each sample as its pydantic message (slow; for tools and
    tests)."""

    __slots__ = ("_rows", "cols", "layout", "payload", "rig", "run_id", "session_id",
                 "shared")

    def __init__(self, lay: Layout, rig: str, run_id: str, session_id: str,
                 shared: Mapping[str, str], cols: dict[str, np.ndarray],
                 payload: bytes | None = None, rows: np.ndarray | None = None) -> None:
        self.layout = lay
        self.rig = rig
        self.run_id = run_id
        self.session_id = session_id
        self.shared = shared
        self.cols = cols  #: the columns taken so far (decoded ones are views, made on use)
        self.payload = payload  #: the bytes it was decoded from (None: built here)
        self._rows = rows

    @property
    def sample(self) -> type[Message]:
        return self.layout.sample

    @property
    def schema(self) -> str:
        return self.layout.schema

    def __getattr__(self, name: str):
        cols = self.cols
        v = cols.get(name)
        if v is not None:
            return v
        rows = self._rows
        if rows is not None and name in self.layout.by_name:
            v = cols[name] = rows[name]
            return v
        try:
            return self.shared[name]
        except KeyError:
            raise AttributeError(name) from None

    def column(self, name: str) -> np.ndarray:
        return getattr(self, name)

    def all_columns(self) -> dict[str, np.ndarray]:
        return {c.name: getattr(self, c.name) for c in self.layout.columns}

    def __len__(self) -> int:
        return len(self.cols["seq"])

    def __repr__(self) -> str:
        seq = self.cols["seq"]
        return (f"<Columns {self.layout.schema} rig={self.rig} n={len(seq)} "
                f"seq={int(seq[0])}…{int(seq[-1])}>")

    def take(self, index) -> Columns:
        """The samples at ``index`` (an index array or a boolean mask), as columns."""
        return Columns(self.layout, self.rig, self.run_id, self.session_id, self.shared,
                       {k: v[index] for k, v in self.all_columns().items()})

    def replace(self, **changes) -> Columns:
        """A copy with some header strings or columns replaced."""
        head = {k: changes.pop(k) for k in ("rig", "run_id", "session_id") if k in changes}
        shared = {**self.shared, **{k: changes.pop(k) for k in list(changes)
                                    if k in self.layout.shared}}
        cols = {**self.all_columns(), **{k: np.asarray(v) for k, v in changes.items()}}
        return Columns(self.layout, head.get("rig", self.rig),
                       head.get("run_id", self.run_id),
                       head.get("session_id", self.session_id), shared, cols)

    def message_fields(self, i: int) -> dict[str, Any]:
        out: dict[str, Any] = {"rig": self.rig, "run_id": self.run_id,
                               "session_id": self.session_id, **self.shared}
        for c in self.layout.columns:
            v = getattr(self, c.name)[i]
            if c.width > 1:
                out[c.name] = tuple(v.tolist())
            elif c.dtype == "f8":
                f = float(v)
                out[c.name] = None if c.nullable and f != f else f
            elif c.dtype == "b1":
                out[c.name] = bool(v)
            else:
                out[c.name] = int(v)
        return out

    def message(self, i: int) -> Message:
        """Sample ``i`` as its message (validated)."""
        return self.layout.sample.model_validate(self.message_fields(i))

    def messages(self) -> list[Message]:
        return [self.message(i) for i in range(len(self))]

    samples = messages

    def batch(self):
        """As the pydantic batch (validated; its wire form, as JSON would carry it)."""
        return self.layout.sample.BATCH.from_samples(self.messages())


def columns(sample: type[Message], rig: str, run_id: str = "", session_id: str = "", *,
            n: int | None = None, **values) -> Columns:
    """Columns built from values a producer computed (arrays or lists; trusted: not checked).
    Fields left out take the model's default; ``n`` when no column gives the length."""
    lay = layout(sample)
    shared = {s: values.pop(s, "") for s in lay.shared}
    cols = {k: np.asarray(v) for k, v in values.items()}
    if n is None:
        n = len(cols["seq"])
    for c in lay.columns:
        if c.name not in cols:
            if c.required:
                raise ValueError(f"{lay.schema}: column {c.name} is required")
            d = np.nan if c.default is None else c.default
            cols[c.name] = np.full((n, c.width) if c.width > 1 else n, d,
                                   dtype=np.uint8 if c.dtype == "b1" else c.dtype)
    return Columns(lay, rig, run_id, session_id, shared, cols)


def concat(batches: list[Columns]) -> Columns:
    """Consecutive batches of one stream and source as one (never more than MAX_BATCH on the
    wire: for processing)."""
    first = batches[0]
    names = [c.name for c in first.layout.columns]
    cols = {k: np.concatenate([getattr(b, k) for b in batches]) for k in names}
    return Columns(first.layout, first.rig, first.run_id, first.session_id, first.shared, cols)


def from_messages(messages) -> Columns:
    """Messages of one stream and source (pydantic) as columns."""
    first = messages[0]
    lay = layout(type(first))
    values: dict[str, list] = {c.name: [] for c in lay.columns}
    for m in messages:
        for c in lay.columns:
            values[c.name].append(getattr(m, c.name))
    cols = {}
    for c in lay.columns:
        v = values[c.name]
        if c.nullable:
            v = [np.nan if x is None else x for x in v]
        cols[c.name] = np.asarray(v, dtype=np.uint8 if c.dtype == "b1" else c.dtype)
    return Columns(lay, first.rig, first.run_id, first.session_id,
                   {s: getattr(first, s) for s in lay.shared}, cols)


def from_batch(batch) -> Columns:
    """A pydantic batch (its wire form: a "not measured" vector is zeros with its bit)."""
    lay = layout(batch.SAMPLE)
    cols = {}
    for c in lay.columns:
        v = getattr(batch, c.name)
        if c.nullable:
            v = [np.nan if x is None else x for x in v]
        cols[c.name] = np.asarray(v, dtype=np.uint8 if c.dtype == "b1" else c.dtype)
    _nan_where_missing(lay, cols)
    return Columns(lay, batch.rig, batch.run_id, batch.session_id,
                   {s: getattr(batch, s) for s in lay.shared}, cols)


def as_columns(obj) -> Columns:
    """Columns, a pydantic batch or a message (or a list of messages) as columns."""
    if isinstance(obj, Columns):
        return obj
    if isinstance(obj, Message):
        return from_messages([obj])
    if isinstance(obj, list):
        return from_messages(obj)
    return from_batch(obj)


def _nan_where_missing(lay: Layout, cols: dict[str, np.ndarray],
                       rows: np.ndarray | None = None) -> None:
    """A vector whose not-measured bit is set is NaN (whatever was sent)."""
    if not lay.not_measured:
        return
    mask = cols[lay.mask_field]
    if not mask.any():
        return
    for name, bit in lay.not_measured:
        where = (mask & bit) != 0
        if where.any():
            v = np.array(cols[name] if rows is None else rows[name], dtype=np.float64)
            v[where] = np.nan
            cols[name] = v


# ---- CDR --------------------------------------------------------------------------------------
def _put_string(buf: bytearray, text: str) -> None:
    b = text.encode()
    _align(buf, 4)
    buf += struct.pack("<I", len(b) + 1)
    buf += b
    buf += b"\0"


def _align(buf: bytearray, n: int) -> None:
    pad = (-(len(buf) - 4)) % n  # CDR aligns relative to the end of the encapsulation
    if pad:
        buf += b"\0" * pad


_MAX_HEADS = 1024
_heads: dict[tuple, tuple[bytes, bytes, bytes]] = {}


def _header_parts(lay: Layout, rig: str, run_id: str, session_id: str,
                  shared: tuple[str, ...]) -> tuple[bytes, bytes, bytes]:
    """The header around its seq range and count, which change with every batch: (up to
    the seqs, from them to the count, after the count); cached (a producer's stay the same)."""
    key = (lay.schema, rig, run_id, session_id, shared)
    parts = _heads.get(key)
    if parts is not None:
        return parts
    buf = bytearray(CDR_LE)
    _put_string(buf, lay.schema)
    _align(buf, 4)
    buf += struct.pack("<I", lay.version)
    for s in (rig, run_id, session_id):
        _put_string(buf, s)
    _align(buf, 8)
    before = bytes(buf)
    buf += b"\0" * _SEQS.size
    mark = len(buf)
    for s in shared:
        _put_string(buf, s)
    _align(buf, 4)
    middle = bytes(buf[mark:])
    buf += b"\0\0\0\0"
    mark = len(buf)
    _align(buf, 8)
    parts = (before, middle, bytes(buf[mark:]))
    if len(_heads) >= _MAX_HEADS:
        _heads.clear()
    _heads[key] = parts
    return parts


def encode(cols: Columns) -> bytes:
    """The batch's CDR bytes (see the module). Not checked: producers give what they computed."""
    lay = cols.layout
    c = cols.all_columns()
    seq = c["seq"]
    n = len(seq)
    if not 1 <= n <= MAX_BATCH:
        raise ValueError(f"a batch holds 1…{MAX_BATCH} samples, not {n}")
    before, middle, after = _header_parts(
        lay, cols.rig, cols.run_id, cols.session_id,
        tuple(cols.shared.get(s, "") for s in lay.shared))
    rows = np.zeros(n, dtype=lay.dtype)
    for col in lay.columns:
        rows[col.name] = c[col.name]
    return b"".join((before, _SEQS.pack(int(seq[0]), int(seq[-1]), n), middle,
                     _U32.pack(n), after, rows.tobytes()))


_U32 = struct.Struct("<I")
_SEQS = struct.Struct("<QQI")
#: header strings already checked, per rule (they repeat on every batch)
_seen: dict[re.Pattern | None, dict[bytes, str]] = {_NAME: {}, _ID: {}, None: {}}


def _string(data: bytes, pos: int, pattern: re.Pattern | None) -> tuple[str, int]:
    """The CDR string at ``pos`` (aligned to 4 first) and the position after it; checked
    against ``pattern`` (else only its length)."""
    pos += -(pos - 4) % 4
    if pos + 4 > len(data):
        raise WireError("truncated header")
    (n,) = _U32.unpack_from(data, pos)
    end = pos + 4 + n
    if not 1 <= n <= 1 + MAX_NAME_LEN or end > len(data):
        raise WireError("a header string of bad length")
    raw = data[pos + 4:end]
    seen = _seen[pattern]
    text = seen.get(raw)
    if text is None:
        if raw[-1] != 0:
            raise WireError("a header string without its terminating NUL")
        try:
            text = raw[:-1].decode()
        except UnicodeDecodeError:
            raise WireError("a header string that is not UTF-8") from None
        if pattern is not None and not pattern.match(text):
            raise WireError(f"{text[:80]!r} is not a name (letters, digits, _ - ., ≤ 64)")
        if len(seen) < _MAX_STRINGS_SEEN:
            seen[raw] = text
    return text, end


class Head(typing.NamedTuple):
    """A batch's header, read without its rows (the source guard and the recorder need no
    more)."""

    schema: str
    version: int
    rig: str
    run_id: str
    session_id: str
    seq_first: int
    seq_last: int
    count: int
    shared: dict[str, str]
    rows_at: int  #: offset of the rows in the payload


def head(payload: bytes, sample: type[Message] | None = None) -> Head:
    """The header of a batch payload (its rows not read): raises :class:`WireError`."""
    if len(payload) > MAX_PAYLOAD_BYTES:
        raise WireError(f"payload of {len(payload)} bytes > {MAX_PAYLOAD_BYTES}")
    if payload[:4] != CDR_LE:
        raise WireError("not little-endian CDR")
    schema, pos = _string(payload, 4, None)
    lay = LAYOUTS.get(schema)
    if lay is None or (sample is not None and lay.sample is not sample):
        want = f" where {layout(sample).schema} was expected" if sample is not None else ""
        raise WireError(f"schema {schema[:80]!r}{want}")
    pos += -(pos - 4) % 4
    if pos + 4 > len(payload):
        raise WireError("truncated header")
    (version,) = _U32.unpack_from(payload, pos)
    if version != lay.version:
        raise WireError(f"{schema} version {version}; this reader knows {lay.version}")
    rig, pos = _string(payload, pos + 4, _NAME)
    run_id, pos = _string(payload, pos, _ID)
    session_id, pos = _string(payload, pos, _ID)
    pos += -(pos - 4) % 8
    if pos + _SEQS.size > len(payload):
        raise WireError("truncated header")
    first, last, count = _SEQS.unpack_from(payload, pos)
    pos += _SEQS.size
    shared = {}
    for name in lay.shared:
        shared[name], pos = _string(payload, pos, _NAME if name == "variant" else None)
    pos += -(pos - 4) % 4
    if pos + 4 > len(payload):
        raise WireError("truncated header")
    (n,) = _U32.unpack_from(payload, pos)
    pos += 4
    pos += -(pos - 4) % 8
    if n != count:
        raise WireError(f"count {count} but {n} rows")
    if not 1 <= n <= MAX_BATCH:
        raise WireError(f"{n} samples; a batch holds 1…{MAX_BATCH}")
    return Head(schema, version, rig, run_id, session_id, first, last, count, shared, pos)


def decode(payload: bytes, sample: type[Message] | None = None) -> Columns:
    """A batch payload as :class:`Columns`, checked once against the model's declarations
    (``sample``: the schema the key carries; None: the one the header names). Raises
    :class:`WireError`."""
    h = head(payload, sample)
    lay = LAYOUTS[h.schema]
    n = h.count
    size = lay.dtype.itemsize
    if len(payload) != h.rows_at + n * size:
        raise WireError(f"{len(payload) - h.rows_at} bytes of rows for {n} rows of {size}")
    rows = np.frombuffer(payload, dtype=lay.dtype, count=n, offset=h.rows_at)
    _check_rows(lay, payload, h.rows_at, n, rows)
    seq = rows["seq"]
    cols = {"seq": seq}
    if int(seq[0]) != h.seq_first or int(seq[-1]) != h.seq_last:
        raise WireError("seq_first/seq_last disagree with the rows")
    if lay.not_measured:
        cols[lay.mask_field] = rows[lay.mask_field]
        _nan_where_missing(lay, cols, rows)
    return Columns(lay, h.rig, h.run_id, h.session_id, h.shared, cols, payload, rows)


def _check_rows(lay: Layout, payload: bytes, at: int, n: int, rows: np.ndarray) -> None:
    wc = lay.words
    words = np.ndarray((n, len(wc.mask)), dtype="<u8", buffer=payload, offset=at)
    ok = ((words & wc.mask) + wc.add) <= wc.limit
    if not ok.all() and not _only_not_measured(lay, rows, ok):
        i, j = np.argwhere(~ok)[0]
        raise WireError(f"{lay.schema}: {wc.names[j]} of sample {i} out of its bounds")
    for c in wc.irregular:
        v = rows[c.name]
        if (c.lo is not None and (v < c.lo).any()) or (c.hi is not None and (v > c.hi).any()) \
                or (c.dtype == "f8" and not c.nullable and not np.isfinite(v).all()):
            raise WireError(f"{lay.schema}: {c.name} out of its bounds")


def _only_not_measured(lay: Layout, rows: np.ndarray, ok: np.ndarray) -> bool:
    """The words that failed are all NaNs of vectors whose not-measured bit is set."""
    if not lay.vectors:
        return False
    ok = ok.copy()
    mask = rows[lay.mask_field]
    for name, bit in lay.vectors:
        base = lay.dtype.fields[name][1] // 8
        width = lay.by_name[name].width
        nan = np.isnan(rows[name].reshape(len(rows), width))
        ok[:, base:base + width] |= nan & ((mask & bit) != 0)[:, None]
    return bool(ok.all())


#: The layouts of every data stream's batch, by the batch's SCHEMA_NAME.
LAYOUTS: dict[str, Layout] = {}
#: By ROS type name (triax_msgs/msg/ImuBatch).
ROS_LAYOUTS: dict[str, Layout] = {}


def register(*samples: type[Message]) -> None:
    for s in samples:
        lay = layout(s)
        LAYOUTS[lay.schema] = lay
        ROS_LAYOUTS[lay.ros_name] = lay


__all__ = ["CDR_LE", "LAYOUTS", "ROS_LAYOUTS", "Column", "Columns", "Head", "Layout",
           "WireError", "as_columns", "columns", "concat", "decode", "encode", "from_batch",
           "from_messages", "head", "layout", "register"]
