"""An image's width and height read from its file header, without decoding any pixel.

Decoding allocates width x height x channels bytes whatever the file's size (a 20000x20000 PNG of a
few hundred kilobytes decodes to 1.2 GB), so the image readers check the pixel count here first
(docs/limits.md). The header layouts are those of the formats' specifications: PNG's IHDR chunk,
JPEG's SOFn segment, the BMP info header, GIF's logical screen, WebP's VP8/VP8L/VP8X chunk, TIFF's
first IFD (tags 256 and 257) and the PNM/PFM text header.
"""

from __future__ import annotations

import struct
from pathlib import Path
from typing import BinaryIO

from odoviz_server.errors import ParseError

#: The formats whose header is read (anything else is refused before decoding).
FORMATS = ("PNG", "JPEG", "BMP", "GIF", "WebP", "TIFF", "PNM")
_JPEG_SOF = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}
_MAX_JPEG_SEGMENTS = 1000  # EXIF/APP segments before the frame header; a real file has a handful
_TIFF_TYPES = {3: ("H", 2), 4: ("I", 4)}  # SHORT, LONG


def image_size(path: Path | str) -> tuple[int, int]:
    """(width, height) in pixels of the image file at ``path``.

    Raises:
        ParseError: the file is not one of :data:`FORMATS`, or its header is cut or malformed.
        OSError: the file cannot be opened.
    """
    with open(path, "rb") as f:
        head = f.read(64)
        try:
            size = _size(f, head)
        except (struct.error, IndexError, ValueError):
            size = None
    if size is None:
        raise ParseError(path, f"cannot read the image size from its header (readable: {', '.join(FORMATS)})")
    width, height = size
    if width <= 0 or height <= 0:
        raise ParseError(path, f"image header gives a size of {width}x{height} pixels")
    return width, height


def _size(f: BinaryIO, head: bytes) -> tuple[int, int] | None:
    if head.startswith(b"\x89PNG\r\n\x1a\n") and head[12:16] == b"IHDR":
        w, h = struct.unpack(">II", head[16:24])
        return w, h
    if head.startswith(b"\xff\xd8"):
        return _jpeg(f)
    if head.startswith(b"BM"):
        header_size = struct.unpack("<I", head[14:18])[0]
        if header_size == 12:  # BITMAPCOREHEADER: 16-bit sizes
            w, h = struct.unpack("<HH", head[18:22])
            return w, h
        w, h = struct.unpack("<ii", head[18:26])
        return w, abs(h)  # negative height: rows stored top-down
    if head[:6] in (b"GIF87a", b"GIF89a"):
        w, h = struct.unpack("<HH", head[6:10])
        return w, h
    if head[:4] == b"RIFF" and head[8:12] == b"WEBP":
        return _webp(head)
    if head[:4] in (b"II*\x00", b"MM\x00*"):
        return _tiff(f, head)
    if head[:1] == b"P" and head[1:2] in b"123456fF" and len(head) > 2:
        return _pnm(f)
    return None


def _jpeg(f: BinaryIO) -> tuple[int, int] | None:
    """The size in the first SOFn segment, walking the segments from the start of the file."""
    f.seek(2)
    for _ in range(_MAX_JPEG_SEGMENTS):
        byte = f.read(1)
        while byte == b"\xff":  # fill bytes before a marker
            byte = f.read(1)
        if not byte:
            return None
        marker = byte[0]
        if marker in (0x01, *range(0xD0, 0xD8)):  # standalone markers carry no length
            continue
        length = struct.unpack(">H", f.read(2))[0]
        if marker in _JPEG_SOF:
            h, w = struct.unpack(">xHH", f.read(5))
            return w, h
        if marker == 0xDA or length < 2:  # scan data before any frame header: malformed
            return None
        f.seek(length - 2, 1)
        if f.read(1) != b"\xff":
            return None
    return None


def _webp(head: bytes) -> tuple[int, int] | None:
    chunk = head[12:16]
    if chunk == b"VP8 ":  # lossy: 14-bit sizes after the 3-byte frame tag and the start code
        w, h = struct.unpack("<HH", head[26:30])
        return w & 0x3FFF, h & 0x3FFF
    if chunk == b"VP8L":  # lossless: 14 bits each of (width - 1) and (height - 1)
        bits = struct.unpack("<I", head[21:25])[0]
        return (bits & 0x3FFF) + 1, ((bits >> 14) & 0x3FFF) + 1
    if chunk == b"VP8X":  # extended: 24 bits each of (width - 1) and (height - 1)
        return int.from_bytes(head[24:27], "little") + 1, int.from_bytes(head[27:30], "little") + 1
    return None


def _tiff(f: BinaryIO, head: bytes) -> tuple[int, int] | None:
    order = "<" if head[:2] == b"II" else ">"
    f.seek(struct.unpack(order + "I", head[4:8])[0])
    count = struct.unpack(order + "H", f.read(2))[0]
    found: dict[int, int] = {}
    for _ in range(count):
        tag, kind, _n, value = struct.unpack(order + "HHI4s", f.read(12))
        if tag in (256, 257) and kind in _TIFF_TYPES:
            code, size = _TIFF_TYPES[kind]
            found[tag] = struct.unpack(order + code, value[:size])[0]
    if 256 in found and 257 in found:
        return found[256], found[257]
    return None


def _pnm(f: BinaryIO) -> tuple[int, int] | None:
    """Width and height: the first two numbers after the magic, skipping whitespace and # comments."""
    f.seek(2)
    numbers: list[int] = []
    text = f.read(1024).decode("ascii", errors="replace")
    for line in text.splitlines():
        for word in line.split("#", 1)[0].split():
            numbers.append(int(word))
            if len(numbers) == 2:
                return numbers[0], numbers[1]
    return None
