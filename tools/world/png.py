"""A tiny PNG writer (8-bit RGB, zlib, no filters) and a reader (numpy and zlib only).

The reader returns what OpenCV's `cv2.imread(path)` (IMREAD_COLOR) gives, in RGB order rather
than BGR: every PNG becomes 8-bit, 3 channels. Grey is copied to the three channels (1, 2 and
4-bit grey scaled to 0..255), a palette is looked up, alpha is dropped (not composited), 16-bit
samples keep their high byte; gamma and other ancillary chunks are ignored. It reads the five
filter types, and refuses interlaced (Adam7) files, which neither the world nor OpenCV's
`imwrite` writes. Every fault raises PngError with what is wrong.
"""
import struct
import zlib

import numpy as np

SIGNATURE = b"\x89PNG\r\n\x1a\n"
# colour type -> samples per pixel, allowed bit depths
_COLOUR_TYPES = {0: (1, (1, 2, 4, 8, 16)), 2: (3, (8, 16)), 3: (1, (1, 2, 4, 8)), 4: (2, (8, 16)), 6: (4, (8, 16))}
_MAX_SIDE = 1 << 15


class PngError(ValueError):
    """A file that is not a PNG this reader can decode; the message says why."""


def _chunk(kind, data):
    body = kind + data
    return struct.pack(">I", len(data)) + body + struct.pack(">I", zlib.crc32(body) & 0xFFFFFFFF)


def write_png(path, rgb):
    """rgb: u8 [H, W, 3]."""
    img = np.ascontiguousarray(rgb, dtype=np.uint8)
    if img.ndim != 3 or img.shape[2] != 3:
        raise ValueError(f"need an [H, W, 3] image, got {img.shape}")
    h, w, _ = img.shape
    raw = np.concatenate([np.zeros((h, 1), dtype=np.uint8), img.reshape(h, w * 3)], axis=1).tobytes()
    data = SIGNATURE + _chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0))
    data += _chunk(b"IDAT", zlib.compress(raw, 6)) + _chunk(b"IEND", b"")
    with open(path, "wb") as f:
        f.write(data)


def _chunks(data):
    """(type, payload) of every chunk up to IEND; critical chunks' CRCs checked."""
    if data[:8] != SIGNATURE:
        raise PngError("not a PNG file (no PNG signature)")
    pos, out = 8, []
    while True:
        if pos + 8 > len(data):
            raise PngError("truncated (the file ends before its IEND chunk)")
        length, kind = struct.unpack(">I4s", data[pos:pos + 8])
        if length > len(data) - pos - 12:
            raise PngError(f"truncated (chunk {kind!r} claims {length} bytes past the end of the file)")
        payload = data[pos + 8:pos + 8 + length]
        (crc,) = struct.unpack(">I", data[pos + 8 + length:pos + 12 + length])
        critical = not (kind[0] & 0x20)
        if critical and zlib.crc32(kind + payload) & 0xFFFFFFFF != crc:
            raise PngError(f"corrupt (CRC mismatch in chunk {kind.decode('latin-1')!r})")
        out.append((kind, payload))
        pos += 12 + length
        if kind == b"IEND":
            return out


def _unfilter(raw, height, stride, bpp):
    """Undo the per-row filters: raw holds height rows of 1 + stride bytes. Returns u8
    [height, stride]."""
    rows = raw.reshape(height, stride + 1)
    types = rows[:, 0]
    if types.max(initial=0) > 4:
        bad = int(np.argmax(types > 4))
        raise PngError(f"corrupt (row {bad} has filter type {int(types[bad])}; PNG has 0..4)")
    filt = rows[:, 1:].astype(np.int32)
    if (types <= 2).all():
        # None, Sub, Up only: row by row, each in closed form
        out = np.zeros((height, stride), dtype=np.int32)
        prev = np.zeros(stride, dtype=np.int32)
        for r in range(height):
            t, x = types[r], filt[r]
            if t == 0:
                cur = x
            elif t == 2:
                cur = (x + prev) & 0xFF
            else:  # Sub: a running sum of every bpp-th byte
                cur = np.zeros(stride, dtype=np.int64)
                for k in range(bpp):
                    cur[k::bpp] = np.cumsum(x[k::bpp])
                cur = (cur & 0xFF).astype(np.int32)
            out[r] = cur
            prev = cur
        return out.astype(np.uint8)
    # Average and Paeth depend on the left and upper neighbours: sweep the anti-diagonals d = row
    # + pixel of the grid, every element of one diagonal independent of the others. The grid is
    # stored skewed, diagonal-major (Xs[d, r] is pixel (r, d - r)), so that each step reads and
    # writes contiguous slices.
    units = stride // bpp
    x = filt.reshape(height, units, bpp)
    ndiag = height + units - 1
    rr, jj = np.meshgrid(np.arange(height), np.arange(units), indexing="ij")
    xs = np.zeros((ndiag, height, bpp), dtype=np.int32)
    xs[rr + jj, rr] = x
    # rec[d + 2, r + 1] is the reconstructed pixel (r, d - r); row 0 and diagonals 0, 1 stay
    # zero: the bytes left of and above the image
    rec = np.zeros((ndiag + 2, height + 1, bpp), dtype=np.int32)
    t_all = types.astype(np.int32)[:, None]
    for d in range(ndiag):
        lo, hi = max(0, d - units + 1), min(height - 1, d) + 1
        a = rec[d + 1, lo + 1:hi + 1]   # left: pixel (r, j - 1), diagonal d - 1
        b = rec[d + 1, lo:hi]           # up: pixel (r - 1, j), diagonal d - 1
        c = rec[d, lo:hi]               # upper left: pixel (r - 1, j - 1), diagonal d - 2
        t = t_all[lo:hi]
        p = a + b - c
        pa, pb, pc = np.abs(p - a), np.abs(p - b), np.abs(p - c)
        pred = np.where((pa <= pb) & (pa <= pc), a, np.where(pb <= pc, b, c))
        pred = np.where(t == 3, (a + b) >> 1, pred)
        pred = np.where(t == 2, b, pred)
        pred = np.where(t == 1, a, pred)
        pred = np.where(t == 0, 0, pred)
        rec[d + 2, lo + 1:hi + 1] = (xs[d, lo:hi] + pred) & 0xFF
    return rec[rr + jj + 2, rr + 1].reshape(height, stride).astype(np.uint8)


def read_png(path):
    """u8 [H, W, 3] RGB, as cv2.imread(path) reads it (there BGR); see the module docstring.
    Raises PngError (a ValueError) for a file it cannot decode, OSError if it cannot be read."""
    with open(path, "rb") as f:
        data = f.read()
    chunks = _chunks(data)
    if chunks[0][0] != b"IHDR" or len(chunks[0][1]) != 13:
        raise PngError("corrupt (the first chunk is not a 13-byte IHDR)")
    width, height, depth, colour, compression, filtering, interlace = struct.unpack(">IIBBBBB", chunks[0][1])
    if colour not in _COLOUR_TYPES or depth not in _COLOUR_TYPES[colour][1]:
        raise PngError(f"corrupt (colour type {colour} with bit depth {depth} is not a PNG format)")
    if compression != 0 or filtering != 0:
        raise PngError(f"corrupt (compression method {compression}, filter method {filtering}; PNG has 0 and 0)")
    if interlace == 1:
        raise PngError("interlaced (Adam7) PNG files are not read; save it without interlacing")
    if interlace != 0:
        raise PngError(f"corrupt (interlace method {interlace})")
    if not (0 < width <= _MAX_SIDE and 0 < height <= _MAX_SIDE):
        raise PngError(f"{width} x {height} pixels: sides of 1 .. {_MAX_SIDE} are read")
    samples = _COLOUR_TYPES[colour][0]
    bits = samples * depth
    stride = (width * bits + 7) // 8
    bpp = max(1, bits // 8)
    palette = None
    idat = []
    for kind, payload in chunks[1:]:
        if kind == b"PLTE":
            if len(payload) % 3 or not 3 <= len(payload) <= 768:
                raise PngError(f"corrupt (a PLTE chunk of {len(payload)} bytes)")
            palette = np.frombuffer(payload, dtype=np.uint8).reshape(-1, 3)
        elif kind == b"IDAT":
            idat.append(payload)
    if not idat:
        raise PngError("no image data (no IDAT chunk)")
    if colour == 3 and palette is None:
        raise PngError("corrupt (a palette image without a PLTE chunk)")
    try:
        raw = zlib.decompress(b"".join(idat))
    except zlib.error as e:
        raise PngError(f"corrupt image data ({e})") from None
    need = height * (stride + 1)
    if len(raw) < need:
        raise PngError(f"truncated image data ({len(raw)} bytes where {width} x {height} needs {need})")
    rows = _unfilter(np.frombuffer(raw[:need], dtype=np.uint8), height, stride, bpp)
    if depth == 16:
        values = rows.reshape(height, width, samples, 2)[..., 0]  # the high byte
    elif depth == 8:
        values = rows.reshape(height, width, samples)
    else:
        per_byte = 8 // depth
        shifts = (8 - depth * (1 + np.arange(per_byte))).astype(np.uint8)
        unpacked = (rows[:, :, None] >> shifts) & ((1 << depth) - 1)
        values = unpacked.reshape(height, -1)[:, :width, None].astype(np.uint8)
        if colour == 0:
            values = (values.astype(np.uint16) * 255 // ((1 << depth) - 1)).astype(np.uint8)
    if colour == 3:
        index = values[..., 0]
        if int(index.max()) >= len(palette):
            raise PngError(f"corrupt (palette index {int(index.max())} of a {len(palette)}-colour palette)")
        return palette[index]
    if colour in (0, 4):
        return np.repeat(values[..., :1], 3, axis=2)
    return np.ascontiguousarray(values[..., :3])
