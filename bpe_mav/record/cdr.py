"""The project's own messages as ROS 2 CDR (XCDR1, little endian) with ros2msg schemas.

A ``Struct`` is a flat ros2msg definition: the primitives float64, uint32, uint8 and bool,
and sequences of them or of strings (``float64[]``, ``string[]``). Foxglove and mcap's ROS 2
decoder read them with no plug-in. This module writes them (``encode``: one ``struct.pack``
for the whole message, its format made once for each shape, i.e. each set of sequence
lengths), reads them back as the dicts the JSON records were (``decode``) and reads a whole
topic of same-length records into numpy columns in one pass (``columns``). Alignment is to
each primitive's size, counted from the start of the body (after the 4-byte header), as CDR
has it.

Conventions kept from the JSON records: a field in ``rows`` is a list of rows of that
width (``positions_m``: one [x, y, z] per vehicle), flattened on the wire, and in a
``nan_rows`` field a row of NaN stands for None (a vehicle with no command); a ``nullable``
field is None when its sequence is empty (or, a float64, when NaN); ``zipped`` names a list
of dicts that decode rebuilds from parallel sequences (``bearings`` from ``bearing_vehicle``,
``bearing_g`` and ``bearing_age_s``; the rows of ``bearing_g`` as many as the vehicles).
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass, field
from typing import Any, Callable, Iterable

import numpy as np

HEADER = b"\x00\x01\x00\x00"
_PRIM = {"float64": ("d", 8, "<f8"), "uint32": ("I", 4, "<u4"), "uint8": ("B", 1, "u1"), "bool": ("?", 1, "?")}
_U32 = struct.Struct("<I")


def _pad(n: int, align: int) -> int:
    return -n % align


@dataclass(frozen=True)
class Struct:
    """A message type: its ros2msg name (``bpe_mav/msg/ControlStep``), its fields in order as
    (name, type), and the conventions of the module docstring."""

    name: str
    fields: tuple[tuple[str, str], ...]
    rows: dict[str, int] = field(default_factory=dict)
    nullable: frozenset[str] = frozenset()
    nan_rows: frozenset[str] = frozenset()
    zipped: dict[str, tuple[tuple[str, str], ...]] = field(default_factory=dict)

    def __post_init__(self) -> None:
        for name, kind in self.fields:
            if kind not in _PRIM and kind.removesuffix("[]") not in (*_PRIM, "string"):
                raise ValueError(f"{self.name}: field {name} of type {kind} is not one this module writes")

    @property
    def schema(self) -> str:
        """The ros2msg text."""
        return "".join(f"{kind} {name}\n" for name, kind in self.fields)

    def encode(self, values: dict[str, Any]) -> bytes:
        """The CDR message (header and body) of ``values`` (a float64[] field may be a numpy array)."""
        codec = _codec(self)
        shape, args = codec.args(values)
        packer = codec.packers.get(shape)
        if packer is None:
            packer = codec.packers[shape] = struct.Struct(_format(self, shape))
        return HEADER + packer.pack(*args)

    def decode(self, data: bytes) -> dict[str, Any]:
        """A CDR message back as the dict it was written from (see the module docstring)."""
        return _codec(self).decode(data)

    def pick(self, names: Iterable[str]) -> Callable[[bytes], dict[str, Any]]:
        """A decoder of only the fields ``names`` (a zipped name brings its parts): the others
        are stepped over, not read (a live view reads two fields of each step); a ``rows``
        field comes as a numpy array (count, width), NaN rows kept."""
        key = (self.name, tuple(names))
        got = _PICKERS.get(key)
        if got is None:
            full = frozenset(key[1]) | {f for z, parts in self.zipped.items() if z in key[1] for _, f in parts}
            got = _PICKERS[key] = _generate_decode(self, full)
        return got

    def columns(self, records: list[bytes]) -> dict[str, np.ndarray]:
        """Every primitive and primitive-sequence field of records of one length, as numpy
        columns in one pass (``rows`` fields shaped (N, count, width)), up to the first
        string sequence; a sequence's length is read from the first record. Raises
        ValueError for records of different lengths."""
        if not records:
            return {}
        size = len(records[0])
        if any(len(r) != size for r in records):
            raise ValueError(f"{self.name}: records of different lengths")
        first = records[0]
        names: list[str] = []
        formats: list[Any] = []
        offsets: list[int] = []
        shapes = {}
        pos = 4
        for name, kind in self.fields:
            if kind in _PRIM:
                _, sz, np_fmt = _PRIM[kind]
                pos += _pad(pos - 4, sz)
                names.append(name)
                formats.append(np_fmt)
                offsets.append(pos)
                pos += sz
                continue
            item = kind[:-2]
            if item not in _PRIM:
                break  # strings: no fixed place after them
            _, sz, np_fmt = _PRIM[item]
            pos += _pad(pos - 4, 4)
            (n,) = _U32.unpack_from(first, pos)
            pos += 4
            if n:
                pos += _pad(pos - 4, sz)
                names.append(name)
                formats.append((np_fmt, (n,)))
                offsets.append(pos)
                if name in self.rows:
                    shapes[name] = (n // self.rows[name], self.rows[name])
            pos += n * sz
        dtype = np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": size})
        table = np.frombuffer(b"".join(records), dtype=dtype)
        return {name: (table[name].reshape(len(records), *shapes[name]) if name in shapes else table[name].copy())
                for name in names}


def _format(st: Struct, shape: tuple) -> str:
    """The struct format of a message body of one shape (a length per sequence field, a
    tuple of byte lengths per string sequence), padding included."""
    out, pos, k = ["<"], 0, 0

    def pad(align: int) -> None:
        nonlocal pos
        p = _pad(pos, align)
        if p:
            out.append(f"{p}x")
            pos += p

    for _, kind in st.fields:
        if kind in _PRIM:
            fmt, size, _ = _PRIM[kind]
            pad(size)
            out.append(fmt)
            pos += size
            continue
        item, n = kind[:-2], shape[k]
        k += 1
        pad(4)
        out.append("I")
        pos += 4
        if item == "string":
            for length in n:
                pad(4)
                out.append(f"I{length + 1}s")
                pos += 4 + length + 1
        elif n:
            fmt, size, _ = _PRIM[item]
            pad(size)
            out.append(f"{n}{fmt}")
            pos += n * size
    return "".join(out)


@dataclass
class _Codec:
    args: Any  # values -> (shape, pack arguments)
    decode: Any  # data -> values
    packers: dict[tuple, struct.Struct]


_CODECS: dict[str, _Codec] = {}
_PICKERS: dict[tuple[str, tuple[str, ...]], Any] = {}


def _codec(st: Struct) -> _Codec:
    """The struct's generated functions (straight-line Python: a loop over the field list
    cost four times as much a message), made once."""
    got = _CODECS.get(st.name)
    if got is None:
        got = _CODECS[st.name] = _Codec(_generate_args(st), _generate_decode(st), {})
    return got


def _generate_args(st: Struct) -> Any:
    lines = ["def f(v):", "    a = []; s = []"]
    for name, kind in st.fields:
        if kind in _PRIM:
            lines.append(f"    x = v.get({name!r})")
            lines.append("    a.append(math.nan if x is None else x)" if kind == "float64" else "    a.append(x)")
            continue
        item = kind[:-2]
        lines.append(f"    x = v.get({name!r})")
        if item == "string":
            lines += ["    x = [t.encode('utf-8') for t in x] if x else []", "    s.append(tuple(len(t) for t in x)); a.append(len(x))",
                      "    for t in x: a.append(len(t) + 1); a.append(t)"]
            continue
        lines.append("    if x is None: x = ()")
        lines.append("    elif isinstance(x, np.ndarray): x = x.ravel().tolist()")
        if name in st.rows:
            w = st.rows[name]
            lines.append(f"    elif x and not isinstance(x[0], (int, float)): x = [c for row in x for c in (row if row is not None else (math.nan,) * {w})]")
        lines += ["    s.append(len(x)); a.append(len(x)); a.extend(x)"]
    lines.append("    return tuple(s), a")
    env: dict[str, Any] = {"np": np, "math": math}
    exec("\n".join(lines), env)
    return env["f"]


def _generate_decode(st: Struct, wanted: frozenset[str] | None = None) -> Any:
    """The decoder of every field, or of those ``wanted`` (the others stepped over)."""
    lines = ["def f(data):", "    pos = 4; r = {}"]
    env: dict[str, Any] = {"struct": struct, "_U32": _U32, "np": np}
    last = max((k for k, (name, _) in enumerate(st.fields) if wanted is None or name in wanted), default=-1)
    for name, kind in st.fields[:last + 1]:
        skip = wanted is not None and name not in wanted
        if kind in _PRIM:
            fmt, size, _ = _PRIM[kind]
            env[f"P_{name}"] = struct.Struct("<" + fmt)
            if size > 1:
                lines.append(f"    pos += -(pos - 4) % {size}")
            if skip:
                lines.append(f"    pos += {size}")
                continue
            lines.append(f"    (x,) = P_{name}.unpack_from(data, pos); pos += {size}")
            lines.append(f"    r[{name!r}] = " + ("None if x != x else x" if name in st.nullable else "x"))
            continue
        item = kind[:-2]
        lines.append("    pos += -(pos - 4) % 4; (n,) = _U32.unpack_from(data, pos); pos += 4")
        if skip and item == "string":
            lines += ["    for _ in range(n):", "        pos += -(pos - 4) % 4; (m,) = _U32.unpack_from(data, pos); pos += 4 + m"]
            continue
        if skip:
            size = _PRIM[item][1]
            lines.append(f"    if n: pos += -(pos - 4) % {size} + n * {size}" if size > 1 else "    pos += n")
            continue
        if item == "string":
            lines += ["    x = []", "    for _ in range(n):", "        pos += -(pos - 4) % 4; (m,) = _U32.unpack_from(data, pos)",
                      "        x.append(bytes(data[pos + 4:pos + 3 + m]).decode('utf-8', 'replace')); pos += 4 + m", f"    r[{name!r}] = x"]
            continue
        fmt, size, np_fmt = _PRIM[item]
        if size > 1:
            lines.append(f"    if n: pos += -(pos - 4) % {size}")
        if wanted is not None and name in st.rows:  # (a picked table of rows: numpy)
            lines.append(f"    x = np.frombuffer(data, {np_fmt!r}, n, pos).reshape(-1, {st.rows[name]}).copy(); pos += n * {size}")
            lines.append(f"    r[{name!r}] = " + ("x if n else None" if name in st.nullable else "x"))
            continue
        lines.append(f"    x = list(struct.unpack_from('<%d{fmt}' % n, data, pos)); pos += n * {size}")
        if name in st.rows:
            w = st.rows[name]
            lines.append(f"    x = [x[k:k + {w}] for k in range(0, n, {w})]")
            if name in st.nan_rows:
                lines.append("    x = [None if all(c != c for c in row) else row for row in x]")
        lines.append(f"    r[{name!r}] = " + ("x or None" if name in st.nullable else "x"))
    for name, parts in st.zipped.items():
        if wanted is not None and name not in wanted:
            continue
        (_, field0), rest = parts[0], parts[1:]
        lines.append(f"    n = len(r[{field0!r}]); cols = [r[{field0!r}]]")
        for _, fld in rest:
            lines.append(f"    c = r[{fld!r}]; w = len(c) // n if n else 0")
            lines.append("    cols.append(c if w == 1 else [c[k * w:(k + 1) * w] for k in range(n)])")
        keys = tuple(k for k, _ in parts)
        lines.append(f"    r[{name!r}] = [dict(zip({keys!r}, row)) for row in zip(*cols)]")
    lines.append("    return r")
    exec("\n".join(lines), env)
    return env["f"]
