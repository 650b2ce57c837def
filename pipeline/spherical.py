"""360-degree video metadata for the panorama MP4s, so that 360 players show them as a sphere.

``add_spherical_metadata(path)`` writes the Spherical Video V1 metadata (Google's RFC, read by YouTube, VLC
and FFmpeg) into an MP4 file: a ``uuid`` box ffcc8263-f855-4a93-8814-587a02521fdd holding an RDF/XML
document (Spherical, Stitched, equirectangular projection, the stitching software) at the end of the
video track's ``trak`` box. The sizes of ``moov`` and ``trak`` grow by the new box; if ``moov`` lies
before the media data (a "fast start" file) every chunk offset (``stco``/``co64``) is moved by the same
amount. The file is rewritten through a temporary file beside it and replaced in one step, so a failure
leaves the original as it was. ``read_spherical_metadata(path)`` returns the XML of a file, or None.

uw360's panorama (``uwkernels.equirect``): the image centre looks along the rig's +z axis, the top row is
the rig's -y direction (up) and longitude grows to the right (+x), the equirectangular convention these
players assume.
"""

from __future__ import annotations

import os
import struct
import tempfile
from pathlib import Path

from .errors import FormatError

SPHERICAL_UUID = bytes.fromhex("ffcc8263f8554a938814587a02521fdd")
_CONTAINERS = {b"moov", b"trak", b"mdia", b"minf", b"stbl", b"edts", b"dinf", b"udta"}


def spherical_xml(software: str = "uw360") -> bytes:
    return (
        '<?xml version="1.0"?>'
        '<rdf:SphericalVideo xmlns:rdf="http://www.w3.org/1999/02/22-rdf-syntax-ns#" '
        'xmlns:GSpherical="http://ns.google.com/videos/1.0/spherical/">'
        "<GSpherical:Spherical>true</GSpherical:Spherical>"
        "<GSpherical:Stitched>true</GSpherical:Stitched>"
        f"<GSpherical:StitchingSoftware>{software}</GSpherical:StitchingSoftware>"
        "<GSpherical:ProjectionType>equirectangular</GSpherical:ProjectionType>"
        "</rdf:SphericalVideo>"
    ).encode("utf-8")


def _boxes(buf: bytes, start: int, end: int, path):
    """(type, offset, header size, total size) of the boxes in buf[start:end]."""
    off = start
    while off < end:
        if end - off < 8:
            raise FormatError(path, f"truncated MP4 box header at byte {off}")
        size, typ = struct.unpack(">I4s", buf[off:off + 8])
        hdr = 8
        if size == 1:
            if end - off < 16:
                raise FormatError(path, f"truncated MP4 box header at byte {off}")
            size = struct.unpack(">Q", buf[off + 8:off + 16])[0]
            hdr = 16
        elif size == 0:
            size = end - off
        if size < hdr or off + size > end:
            raise FormatError(path, f"MP4 box {typ!r} at byte {off} has an impossible size {size}")
        yield typ, off, hdr, size
        off += size


def _child(buf, box, typ, path):
    _, off, hdr, size = box
    return [b for b in _boxes(buf, off + hdr, off + size, path) if b[0] == typ]


def _resize(buf: bytes, box, grow: int) -> bytes:
    """The header of ``box`` with its size increased by grow (32-bit sizes only, as MP4 writers emit for moov)."""
    typ, off, hdr, size = box
    if hdr == 16:
        return buf[off:off + 8] + struct.pack(">Q", size + grow)
    if size + grow >= 2**32:
        raise ValueError("box too large")
    return struct.pack(">I4s", size + grow, typ)


def _video_trak(buf, moov, path):
    for trak in _child(buf, moov, b"trak", path):
        for mdia in _child(buf, trak, b"mdia", path):
            for hdlr in _child(buf, mdia, b"hdlr", path):
                _, off, hdr, _ = hdlr
                # full box: version/flags (4), pre_defined (4), handler_type (4)
                if buf[off + hdr + 8:off + hdr + 12] == b"vide":
                    return trak
    raise FormatError(path, "the MP4 file has no video track")


def _shift_chunk_offsets(moov_bytes: bytearray, delta: int, after: int, path) -> None:
    """Add delta to every stco/co64 entry at or beyond file offset ``after`` inside a moov box held in
    moov_bytes (in place)."""
    def walk(start, end):
        for typ, off, hdr, size in _boxes(moov_bytes, start, end, path):
            if typ in _CONTAINERS:
                walk(off + hdr, off + size)
            elif typ in (b"stco", b"co64"):
                count = struct.unpack(">I", moov_bytes[off + hdr + 4:off + hdr + 8])[0]
                p = off + hdr + 8
                fmt, width = (">I", 4) if typ == b"stco" else (">Q", 8)
                for i in range(count):
                    q = p + i * width
                    value = struct.unpack(fmt, moov_bytes[q:q + width])[0]
                    if value < after:
                        continue
                    value += delta
                    if typ == b"stco" and value >= 2**32:
                        raise FormatError(path, "chunk offsets would overflow 32 bits")
                    moov_bytes[q:q + width] = struct.pack(fmt, value)

    _, _, hdr, size = next(_boxes(moov_bytes, 0, len(moov_bytes), path))
    walk(hdr, size)


def _movie(buf: bytes, path):
    """The top-level boxes, the moov box, its video trak and that track's spherical XML (or None)."""
    top = list(_boxes(buf, 0, len(buf), path))
    moovs = [b for b in top if b[0] == b"moov"]
    if not moovs:
        raise FormatError(path, "not an MP4 file with a movie box (moov)")
    trak = _video_trak(buf, moovs[0], path)
    xml = next((buf[off + hdr + 16:off + size] for _, off, hdr, size in _child(buf, trak, b"uuid", path)
                if buf[off + hdr:off + hdr + 16] == SPHERICAL_UUID), None)
    return top, moovs[0], trak, xml


def _read(path: Path) -> bytes:
    try:
        return path.read_bytes()
    except OSError as exc:
        raise FormatError(path, f"cannot read: {exc.strerror or exc}") from None


def read_spherical_metadata(path) -> bytes | None:
    """The Spherical Video V1 XML of the MP4 file's video track, or None; FormatError when the file cannot
    be read or is not a usable MP4."""
    path = Path(path)
    return _movie(_read(path), path)[3]


def add_spherical_metadata(path, software: str = "uw360") -> Path:
    """Mark the MP4 file ``path`` as an equirectangular 360-degree video (see the module docstring); a file
    already marked is left as it is. Returns the path; FormatError when the file is not a usable MP4."""
    path = Path(path)
    buf = _read(path)
    top, moov, trak, xml = _movie(buf, path)
    if xml is not None:
        return path
    payload = SPHERICAL_UUID + spherical_xml(software)
    box = struct.pack(">I4s", 8 + len(payload), b"uuid") + payload
    grow = len(box)
    _, moov_off, moov_hdr, moov_size = moov
    _, trak_off, trak_hdr, trak_size = trak
    try:
        new_moov = bytearray(
            _resize(buf, moov, grow) + buf[moov_off + moov_hdr:trak_off]
            + _resize(buf, trak, grow) + buf[trak_off + trak_hdr:trak_off + trak_size] + box
            + buf[trak_off + trak_size:moov_off + moov_size])
    except ValueError:
        raise FormatError(path, "the movie box is too large to extend") from None
    if any(t == b"mdat" and off > moov_off for t, off, _, _ in top):
        _shift_chunk_offsets(new_moov, grow, moov_off, path)  # media data after moov moves by the new box
    out = buf[:moov_off] + bytes(new_moov) + buf[moov_off + moov_size:]
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(out)
        os.replace(tmp, path)
    except OSError as exc:
        Path(tmp).unlink(missing_ok=True)
        raise FormatError(path, f"cannot write the 360-degree metadata: {exc.strerror or exc}") from None
    return path


__all__ = ["SPHERICAL_UUID", "add_spherical_metadata", "read_spherical_metadata", "spherical_xml"]
