"""Minimal, dependency-free reader of the GPS position in a JPEG's EXIF (APP1) block.

Only what the build needs: GPSLatitude/Ref, GPSLongitude/Ref, GPSAltitude/Ref. Handles both byte
orders, rationals with zero denominators (ignored) and files without EXIF (returns None). Never
raises on malformed EXIF: a damaged block reads as "no GPS".
"""

from __future__ import annotations

import logging
import struct
from dataclasses import dataclass
from pathlib import Path

log = logging.getLogger(__name__)

_TAG_GPS_IFD = 0x8825
_TYPE_SIZES = {1: 1, 2: 1, 3: 2, 4: 4, 5: 8, 7: 1, 9: 4, 10: 8}


@dataclass(frozen=True)
class ExifGps:
    lat_deg: float
    lon_deg: float
    alt_m: float | None = None


def _app1_exif(data: bytes) -> bytes | None:
    if data[:2] != b"\xff\xd8":
        return None
    i = 2
    n = len(data)
    while i + 4 <= n:
        if data[i] != 0xFF:
            return None
        marker = data[i + 1]
        if marker == 0xFF:  # fill byte
            i += 1
            continue
        if marker in (0xD9, 0xDA):  # end of image / start of scan: no EXIF before the data
            return None
        if 0xD0 <= marker <= 0xD7 or marker == 0x01:
            i += 2
            continue
        (length,) = struct.unpack(">H", data[i + 2 : i + 4])
        seg = data[i + 4 : i + 2 + length]
        if marker == 0xE1 and seg[:6] == b"Exif\x00\x00":
            return seg[6:]
        i += 2 + length
    return None


class _Tiff:
    def __init__(self, buf: bytes) -> None:
        if buf[:2] == b"II":
            self.e = "<"
        elif buf[:2] == b"MM":
            self.e = ">"
        else:
            raise ValueError("bad TIFF byte order")
        self.buf = buf

    def u16(self, off: int) -> int:
        return struct.unpack(self.e + "H", self.buf[off : off + 2])[0]

    def u32(self, off: int) -> int:
        return struct.unpack(self.e + "I", self.buf[off : off + 4])[0]

    def ifd(self, off: int) -> dict[int, tuple[int, int, int]]:
        """tag -> (type, count, value_offset_or_inline_position)."""
        out = {}
        count = self.u16(off)
        for k in range(count):
            e = off + 2 + 12 * k
            tag, typ, cnt = self.u16(e), self.u16(e + 2), self.u32(e + 4)
            size = _TYPE_SIZES.get(typ, 1) * cnt
            pos = e + 8 if size <= 4 else self.u32(e + 8)
            out[tag] = (typ, cnt, pos)
        return out

    def rationals(self, entry) -> list[float]:
        typ, cnt, pos = entry
        vals = []
        for k in range(cnt):
            if typ in (5, 10):
                fmt = "I" if typ == 5 else "i"
                num, den = struct.unpack(self.e + fmt + fmt, self.buf[pos + 8 * k : pos + 8 * k + 8])
                vals.append(num / den if den else float("nan"))
            elif typ == 3:
                vals.append(float(self.u16(pos + 2 * k)))
            elif typ == 4:
                vals.append(float(self.u32(pos + 4 * k)))
            else:
                raise ValueError(f"unexpected EXIF type {typ}")
        return vals

    def ascii(self, entry) -> str:
        typ, cnt, pos = entry
        return self.buf[pos : pos + cnt].split(b"\x00")[0].decode("ascii", "replace").strip()

    def byte(self, entry) -> int:
        return self.buf[entry[2]]


def _dms(vals: list[float]) -> float:
    d = vals[0] if vals else float("nan")
    m = vals[1] if len(vals) > 1 else 0.0
    s = vals[2] if len(vals) > 2 else 0.0
    return d + m / 60.0 + s / 3600.0


def read_exif_gps(path: str | Path) -> ExifGps | None:
    """GPS position from a JPEG's EXIF, or None (no EXIF, no GPS, or malformed)."""
    p = Path(path)
    try:
        with open(p, "rb") as fh:
            head = fh.read(2)
            if head != b"\xff\xd8":
                return None
            data = head + fh.read(1 << 20)  # EXIF lives in the first 64 KiB; allow slack
        exif = _app1_exif(data)
        if exif is None:
            return None
        t = _Tiff(exif)
        ifd0 = t.ifd(t.u32(4))
        if _TAG_GPS_IFD not in ifd0:
            return None
        _, _, pos = ifd0[_TAG_GPS_IFD]
        gps = t.ifd(t.u32(pos))
        if not all(k in gps for k in (1, 2, 3, 4)):
            return None
        lat = _dms(t.rationals(gps[2]))
        lon = _dms(t.rationals(gps[4]))
        if t.ascii(gps[1]).upper().startswith("S"):
            lat = -lat
        if t.ascii(gps[3]).upper().startswith("W"):
            lon = -lon
        alt = None
        if 6 in gps:
            a = t.rationals(gps[6])
            if a and a[0] == a[0]:
                alt = -a[0] if 5 in gps and t.byte(gps[5]) == 1 else a[0]
        if not (lat == lat and lon == lon) or abs(lat) > 90 or abs(lon) > 180:
            return None
        return ExifGps(lat, lon, alt)
    except (OSError, ValueError, struct.error, IndexError) as exc:
        log.debug("%s: unreadable EXIF (%s)", p, exc)
        return None
