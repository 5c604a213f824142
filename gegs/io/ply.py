"""Reading ``.ply`` clouds: the header parsed and the body checked here, then the points read by Open3D.

Open3D pads a truncated PLY with zeros and divides every color property by 255 whatever its type, so the
header decides the vertex count and whether there is color, the body is checked to hold the declared
vertices, and the raw color values are recovered from what Open3D returns. The PLY header grammar is the
largest single parser in the package, hence a module of its own.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from gegs.errors import InputError
from gegs.io.arrays import _NO_COLOR_WARNING
from gegs.io.limits import _check_point_count, clip_token
from gegs.io.open3d_formats import _nonblank_lines, _o3d_read, _read_header_bytes

_PLY_TYPES: dict[str, str] = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}  # fmt: skip
_PLY_TYPE_NAMES = "a PLY type (char, uchar, short, ushort, int, uint, float, double, or int8 ... float64)"


@dataclass
class _PlyElement:
    name: str
    count: int
    props: list[tuple[str, str, str | None]] = field(default_factory=list)  # (name, type, list count type)

    def min_stride(self) -> int:
        """Bytes per item in binary, counting a list as its length field only (exact without lists)."""
        return sum(np.dtype(_PLY_TYPES[ctype if ctype else t]).itemsize for _, t, ctype in self.props)

    @property
    def has_list(self) -> bool:
        return any(ctype for _, _, ctype in self.props)

    def prop_type(self, name: str) -> str | None:
        for pname, t, ctype in self.props:
            if pname == name and ctype is None:
                return t
        return None


@dataclass
class _PlyHeader:
    fmt: str
    elements: list[_PlyElement]
    length: int
    n_lines: int


def _is_ply_end(line: bytes) -> bool:
    r"""``end_header``, then optional blanks and one CR: what ``^end_header[ \t]*\r?\n`` matched."""
    if line.endswith(b"\r"):
        line = line[:-1]
    return line.startswith(b"end_header") and line.rstrip(b" \t") == b"end_header"


def _parse_ply_header(path: Path, source: str) -> _PlyHeader:
    with open(path, "rb") as f:
        magic = f.read(4)
    if not re.match(rb"ply\r?\n", magic):
        raise InputError(source, "not a PLY file (bad magic)", expected="'ply' on the first line",
                         got=f"first bytes {magic!r}", field="header")
    raw, length = _read_header_bytes(path, source, _is_ply_end, "PLY", "end_header")
    lines = raw.decode("ascii", errors="replace").splitlines()
    fmt = None
    elements: list[_PlyElement] = []
    for lineno, line in enumerate(lines[1:], start=2):
        tok = line.split()
        if not tok or tok[0] in ("comment", "obj_info", "end_header"):
            continue
        where = f"header line {lineno}"
        if tok[0] == "format":
            if len(tok) < 2 or tok[1] not in ("ascii", "binary_little_endian", "binary_big_endian"):
                raise InputError(source, f"unknown PLY format on {where}",
                                 expected="ascii, binary_little_endian or binary_big_endian",
                                 got=clip_token(" ".join(tok[1:])) or "nothing", field="format")
            fmt = tok[1]
        elif tok[0] == "element":
            if len(tok) != 3 or not re.fullmatch(r"\d+", tok[2]):
                raise InputError(source, f"bad element line on {where}", expected="'element <name> <count>'",
                                 got=clip_token(line.strip()), field="element")
            elements.append(_PlyElement(tok[1], int(tok[2])))
        elif tok[0] == "property":
            if not elements:
                raise InputError(source, f"property before any element on {where}",
                                 got=clip_token(line.strip()), field="property")
            if len(tok) == 5 and tok[1] == "list":
                ctype, itype, pname = tok[2], tok[3], tok[4]
                if ctype not in _PLY_TYPES or itype not in _PLY_TYPES:
                    raise InputError(source, f"unknown property type on {where}",
                                     expected=_PLY_TYPE_NAMES,
                                     got=clip_token(line.strip()), field="property")
                elements[-1].props.append((pname, itype, ctype))
            elif len(tok) == 3:
                if tok[1] not in _PLY_TYPES:
                    raise InputError(source, f"unknown property type on {where}",
                                     expected=_PLY_TYPE_NAMES,
                                     got=clip_token(tok[1]), field="property")
                elements[-1].props.append((tok[2], tok[1], None))
            else:
                raise InputError(source, f"bad property line on {where}",
                                 expected="'property <type> <name>' or 'property list <type> <type> <name>'",
                                 got=clip_token(line.strip()), field="property")
        else:
            raise InputError(source, f"unexpected keyword in PLY header on {where}",
                             expected="format, element, property, comment or end_header",
                             got=clip_token(tok[0]), field="header")
    if fmt is None:
        raise InputError(source, "PLY header has no format line", expected="'format <kind> 1.0'",
                         field="format")
    return _PlyHeader(fmt, elements, length, len(lines))


def _check_ply_body(path: Path, source: str, hdr: _PlyHeader, vertex: _PlyElement, warnings: list[str]) -> None:
    """Refuse a body too short for the vertices the header declares (Open3D would pad them)."""
    with open(path, "rb") as f:
        f.seek(hdr.length)
        body = f.read()
    n = vertex.count
    before = hdr.elements[: hdr.elements.index(vertex)]
    if hdr.fmt == "ascii":
        lines = _nonblank_lines(body)
        skip = sum(e.count for e in before)
        vlines = lines[skip: skip + n]
        if len(vlines) < n:
            raise InputError(
                source,
                "file is truncated or its header lies: fewer vertex lines than declared",
                expected=f"{n} vertex lines (element vertex {n})",
                got=f"{len(vlines)} lines",
                field="element vertex",
            )
        nprops = len(vertex.props)
        if not vertex.has_list:
            for lineno, ln in vlines:
                k = len(ln.split())
                if k != nprops:
                    raise InputError(
                        source,
                        f"malformed vertex on line {hdr.n_lines + lineno}",
                        expected=f"{nprops} values per vertex",
                        got=f"{k} values",
                        field="element vertex",
                    )
        tokens = b" ".join(ln for _, ln in vlines).split()
        try:
            np.array(tokens, dtype=np.float64)
        except ValueError:
            for lineno, ln in vlines:
                try:
                    np.array(ln.split(), dtype=np.float64)
                except ValueError:
                    raise InputError(
                        source,
                        f"non-numeric vertex value on line {hdr.n_lines + lineno}",
                        expected="numbers",
                        got=repr(ln.decode("ascii", errors="replace")[:60]),
                        field="element vertex",
                    ) from None
        total = sum(e.count for e in hdr.elements)
        if len(lines) < total:
            warnings.append("file is truncated after the vertex data (later elements incomplete); "
                            "the vertices were read")
        return
    offset = sum(e.count * e.min_stride() for e in before)
    stride = vertex.min_stride()
    need = offset + n * stride
    if len(body) < need:
        got_n = max(0, (len(body) - offset) // stride) if stride else 0
        raise InputError(
            source,
            "file is truncated or its header lies: body too short for the declared vertices",
            expected=f"{n} vertices ({need} bytes of vertex data)",
            got=f"{got_n} vertices ({len(body)} bytes)",
            field="element vertex",
        )
    if len(body) < sum(e.count * e.min_stride() for e in hdr.elements):
        warnings.append("file is truncated after the vertex data (later elements incomplete); "
                        "the vertices were read")


def _read_ply(path: Path, source: str, max_points: int) -> tuple[np.ndarray, np.ndarray | None, list[str]]:
    warnings: list[str] = []
    hdr = _parse_ply_header(path, source)
    vertex = next((e for e in hdr.elements if e.name == "vertex"), None)
    if vertex is None:
        raise InputError(source, "PLY has no vertex element", expected="'element vertex N'",
                         got=clip_token(", ".join(f"element {e.name} {e.count}" for e in hdr.elements))
                         or "no elements", field="element vertex")
    names = [p[0] for p in vertex.props]
    missing = [c for c in ("x", "y", "z") if vertex.prop_type(c) is None]
    if missing:
        raise InputError(source, "PLY vertex has no x/y/z", expected="properties x, y, z",
                         got=clip_token(", ".join(names)) or "no properties", field="element vertex")
    _check_point_count(source, vertex.count, max_points, "element vertex")
    _check_ply_body(path, source, hdr, vertex, warnings)
    xyz, o3d_rgb = _o3d_read(path, "ply")
    if xyz.shape[0] != vertex.count:
        raise InputError(source, "Open3D could not read all the vertices", expected=f"{vertex.count} vertices",
                         got=f"{xyz.shape[0]}", field="element vertex")
    ctypes = [vertex.prop_type(c) for c in ("red", "green", "blue")]
    rgb: np.ndarray | None = None
    if all(ctypes) and o3d_rgb is not None and o3d_rgb.shape[0] == xyz.shape[0]:
        raw = o3d_rgb * 255.0  # Open3D divides every color property by 255, whatever its type
        if all(np.dtype(_PLY_TYPES[t]).kind in "iu" for t in ctypes if t):
            rgb = np.rint(raw).astype(np.int64)
        else:
            rgb = raw
    else:
        other = [c for c in ("r", "g", "b", "diffuse_red", "diffuse_green", "diffuse_blue") if c in names]
        note = f" (properties {', '.join(other)} are not read: name them red/green/blue)" if other else ""
        warnings.append(_NO_COLOR_WARNING + note)
    return xyz, rgb, warnings
