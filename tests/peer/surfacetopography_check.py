#!/usr/bin/env python3
"""Independent check of gonio's readers for formats without a redistributable real file.

Builds the small files the Rust unit tests build (`src/afm/mdt.rs`, `nid.rs` (EZD),
`plux.rs`, `vk4.rs`, `lext.rs`) from the same format descriptions, but with its own code,
writes them into the folder given as the argument (`built.mdt`, `built.ezd`, `built.plux`,
`built.vk4`, `built.lext`),
then reads each with SurfaceTopography (PyPI, checked with 1.27.1) and prints, one JSON object
a line, what that reader makes of each channel: `file`, `reader`, `channel`, `nb_grid_pts`,
`physical_sizes`, `unit` and `rows`, the heights as a list of lines (`rows[j][i]` is
`h[i, j]`, i along x; a masked point is `null`).

    .ci/surfacetopography            # a venv with SurfaceTopography 1.27.1; prints its python
    PYTHON tests/peer/surfacetopography_check.py DIR

The Rust integration test `afm::surfacetopography_reads_the_built_files_as_gonio_does`
(tests/it/afm.rs) runs this with `GONIO_SURFACETOPOGRAPHY_PYTHON`, checks that the files are
the ones the Rust builders make (the same bytes as `tests/peer/built/`; for the PLUx zip the
same members, since two zip writers do not deflate alike) and compares gonio's reading of
them with these lines.
"""

import io
import json
import math
import os
import struct
import sys
import zipfile

import numpy as np


def mdt():
    """NT-MDT: a text frame (type 3), then a scanned frame (type 0) titled `Height`, 1 dot."""
    header_size = 22

    def frame(kind, title, dots):
        var_size = 77
        body = b""
        for off, step, unit in [(0.0, 0.5, -2), (0.0, 0.25, -2), (10.0, 0.5, -1)]:
            body += struct.pack("<ffh", off, step, unit)
        body = body.ljust(var_size, b"\0")
        body += struct.pack("<4H", 0, 3, 2, dots)
        if dots:
            body += b"\xaa" * (14 + 16 * dots)
        body += struct.pack("<6h", 0, 2, -4, 100, -100, 7)
        body += struct.pack("<I", len(title)) + title.encode()
        head = struct.pack("<IH", header_size + len(body), kind) + bytes([0, 1])
        head += struct.pack("<6H", 2024, 1, 2, 3, 4, 5) + struct.pack("<H", var_size)
        return head + body

    text = struct.pack("<IH", header_size + 4, 3) + bytes([0, 1])
    text += struct.pack("<6H", 2024, 1, 2, 3, 4, 5) + struct.pack("<H", 0) + b"\0" * 4
    frames = text + frame(0, "Height", 1)
    head = bytearray(33)
    head[:4] = b"\x01\xb0\x93\xff"
    head[4:8] = struct.pack("<I", len(frames))
    head[12:14] = struct.pack("<H", 1)
    return bytes(head) + frames


def ezd():
    """easyScan EZD: no group name, `Frame=Scan forward`, 8-bit unsigned counts."""
    h = (
        "[DataSet]\r\nVersion=1\r\nGroupCount=1\r\nGr0-Count=1\r\nGr0-Ch0=DataSet-0:0\r\n\r\n"
        "[DataSet-Info]\r\nDate=02-01-2024\r\nTime=10:00:00\r\n\r\n[DataSet-0:0]\r\n"
        "Frame=Scan forward\r\nPoints=3\r\nLines=2\r\n"
        "Dim0Range=6\r\nDim0Unit=um\r\nDim1Range=4\r\nDim1Unit=um\r\nDim2Name=Topography\r\n"
        "Dim2Unit=nm\r\nDim2Min=-128\r\nDim2Range=256\r\nSaveMode=Binary\r\nSaveBits=8\r\n"
        "SaveSign=Unsigned\r\nSaveOrder=Intel\r\n#!"
    )
    return h.encode() + bytes([0, 1, 2, 128, 255, 64])


def plux():
    """Sensofar PLUx: index.xml (3 x 2, 0.5 x 0.25 um pixels), recipe.txt, LAYER_0.raw."""
    index = (
        '<?xml version="1.0"?><xml><GENERAL><DATE>2024-01-02</DATE>'
        "<IMAGE_SIZE_X>3</IMAGE_SIZE_X><IMAGE_SIZE_Y>2</IMAGE_SIZE_Y>"
        "<FOV_X>0.5</FOV_X><FOV_Y>0.25</FOV_Y></GENERAL>"
        "<INFO><ITEM_0><NAME>Device</NAME><VALUE>S neox</VALUE></ITEM_0></INFO>"
        "<LAYER_0><FILENAME_Z>LAYER_0.raw</FILENAME_Z></LAYER_0></xml>"
    )
    raw = struct.pack("<6f", 1.0, 2.0, 3.0, math.nan, -5.0, 6.0)
    out = io.BytesIO()
    with zipfile.ZipFile(out, "w", zipfile.ZIP_DEFLATED) as z:
        z.writestr("index.xml", index)
        z.writestr("recipe.txt", "<xml></xml>")
        z.writestr("LAYER_0.raw", raw)
    return out.getvalue()


def vk4():
    """Keyence VK4: 16-bit heights 3 x 2 (2 pm per count, pitches 500 x 250 nm), 8-bit light."""
    b = bytearray(84 + 304)
    b[:4] = b"VK4_"

    def put(at, v):
        b[at : at + 4] = struct.pack("<I", v)

    put(84, 304)
    put(252, 500_000)
    put(256, 250_000)
    put(260, 2)

    def image(bits, values):
        at = len(b)
        b.extend(struct.pack("<7I", 3, 2, bits, 0, len(values) * bits // 8, 0, 0))
        b.extend(b"\0" * 768)
        for v in values:
            b.extend(struct.pack("<I", v)[: bits // 8])
        return at

    put(12 + 4 * 6, image(16, [0, 1, 2, 1000, 65535, 7]))
    put(12 + 4 * 3, image(8, [0, 128, 255, 64, 32, 16]))
    return bytes(b)


def tiff(pages):
    """A little-endian TIFF: per page its strip, then each tag value longer than 4 bytes (in tag
    order, padded to an even length), then its directory; a page's `exif` tags go into a
    sub-directory written before the page's own, which tag 34665 points at."""
    out = bytearray(b"II*\0\0\0\0\0")
    sizes = {2: 1, 3: 2, 4: 4, 7: 1}
    fmt = {3: "<H", 4: "<I"}

    def directory(tags, extra):
        """Writes the values that do not fit, then the directory; returns its offset and where
        its next-directory pointer is."""
        entries = []
        for tag, kind, value in sorted(tags + extra):
            if kind in fmt:
                raw = b"".join(struct.pack(fmt[kind], v) for v in value)
                count = len(value)
            else:
                raw = value
                count = len(value) // sizes[kind]
            if len(raw) > 4:
                at = len(out)
                out.extend(raw + b"\0" * (len(raw) % 2))
                raw = struct.pack("<I", at)
            entries.append(struct.pack("<HHI", tag, kind, count) + raw.ljust(4, b"\0"))
        at = len(out)
        out.extend(struct.pack("<H", len(entries)) + b"".join(entries))
        out.extend(b"\0\0\0\0")
        return at, len(out) - 4

    link = 4
    for p in pages:
        strip = len(out)
        out.extend(p["data"] + b"\0" * (len(p["data"]) % 2))
        extra = [(273, 4, [strip]), (279, 4, [len(p["data"])])]
        if "exif" in p:
            exif, _ = directory(p["exif"], [])
            extra.append((34665, 4, [exif]))
        at, next_link = directory(p["tags"], extra)
        out[link : link + 4] = struct.pack("<I", at)
        link = next_link
    return bytes(out)


def lext():
    """Olympus LEXT: page 0 the 16-bit laser intensity carrying the `TiffTagDescData` XML and
    an Exif directory whose DeviceSettingDescription is the `ExifTagDescData` XML; page 1
    `HEIGHT`, 16-bit counts; page 2 `COLOR`, an RGB picture. Pixels 0.5 x 0.25 um, 10 nm per
    height count, MakerCalibrationValue X, Y, Z = 1000000, 999000, 1010000 (millionths)."""
    desc = (
        '<?xml version="1.0" encoding="UTF-8"?><TiffTagDescData version="1.0">'
        "<HeightInfo><HeightDataPerPixelX>500000</HeightDataPerPixelX>"
        "<HeightDataPerPixelY>250000</HeightDataPerPixelY>"
        "<HeightDataPerPixelZ>10000</HeightDataPerPixelZ>"
        "<HeightDataUnitX>2</HeightDataUnitX><HeightDataUnitY>2</HeightDataUnitY>"
        "<HeightDataUnitZ>2</HeightDataUnitZ></HeightInfo>"
        "<IntensityInfo><IntensityDataPerPixelX>500000</IntensityDataPerPixelX>"
        "<IntensityDataPerPixelY>250000</IntensityDataPerPixelY>"
        "<IntensityDataPerPixelZ>1</IntensityDataPerPixelZ></IntensityInfo>"
        "</TiffTagDescData>"
    )
    exif = (
        '<?xml version="1.0" encoding="UTF-8"?><ExifTagDescData version="1.0">'
        "<ImageCommonSettingsInfo><MakerCalibrationValueX>1000000</MakerCalibrationValueX>"
        "<MakerCalibrationValueY>999000</MakerCalibrationValueY>"
        "<MakerCalibrationValueZ>1010000</MakerCalibrationValueZ>"
        "</ImageCommonSettingsInfo></ExifTagDescData>"
    )

    def page(description, bits, samples, values):
        photometric = 2 if samples == 3 else 1
        tags = [
            (256, 4, [3]),
            (257, 4, [2]),
            (258, 3, [bits] * samples),
            (259, 3, [1]),
            (262, 3, [photometric]),
            (270, 2, description.encode() + b"\0"),
            (277, 3, [samples]),
            (278, 4, [2]),
        ]
        data = b"".join(struct.pack("<H" if bits == 16 else "<B", v) for v in values)
        return {"tags": tags, "data": data}

    intensity = page(desc, 16, 1, [0, 100, 200, 4095, 1000, 2])
    # ASCII, not the Exif standard's UNDEFINED: SurfaceTopography 1.27.1 drops byte values.
    intensity["exif"] = [(0xA40B, 2, exif.encode() + b"\0")]
    height = page("HEIGHT", 16, 1, [0, 1, 300, 1000, 60000, 65535])
    color = page("COLOR", 8, 3, list(range(18)))
    return tiff([intensity, height, color])


def channels(path, reader):
    """One JSON-ready dict per channel SurfaceTopography reads from `path`."""
    out = []
    for ch in reader.channels:
        t = ch.topography()
        h = t.heights()
        mask = np.ma.getmaskarray(h)
        rows = [
            [None if mask[i, j] else float(h[i, j]) for i in range(h.shape[0])]
            for j in range(h.shape[1])
        ]
        out.append(
            {
                "file": os.path.basename(path),
                "reader": type(reader).__name__,
                "channel": ch.name,
                "nb_grid_pts": [int(n) for n in t.nb_grid_pts],
                "physical_sizes": [float(s) for s in t.physical_sizes],
                "unit": t.unit,
                "rows": rows,
            }
        )
    return out


if __name__ == "__main__":
    if len(sys.argv) != 2:
        sys.exit(f"usage: {sys.argv[0]} DIR (the folder to write the built files into)")
    from SurfaceTopography import open_topography
    from SurfaceTopography import __version__ as st_version

    if st_version != "1.27.1":
        print(f"warning: SurfaceTopography {st_version}, checked with 1.27.1", file=sys.stderr)
    for name, build in [
        ("built.mdt", mdt),
        ("built.ezd", ezd),
        ("built.plux", plux),
        ("built.vk4", vk4),
        ("built.lext", lext),
    ]:
        path = os.path.join(sys.argv[1], name)
        with open(path, "wb") as f:
            f.write(build())
        for line in channels(path, open_topography(path)):
            print(json.dumps(line))
