#!/usr/bin/env python3
"""Derives tests/data/plus-tissue/ from PlusToolkit/PlusLibData (BSD-3, its LICENSE
copied beside the files): six frames of each of two real B-mode recordings, cropped to
the scanned area, written back as PLUS sequence files (zlib-compressed, each kept
frame's timestamp and ProbeToTracker transform). The simulator's `--tissue` reads them
(docs/simulator.md, "Real tissue below the skin").

    python3 scripts/derive_plus_tissue.py PATH/TO/PlusLibData/TestImages tests/data/plus-tissue

Needs only the standard library. The crop is the bounding box of the columns and rows
that are image (grey above 2) in more than half of their pixels, averaged over the
recording's frames.
"""
import sys
import zlib
from pathlib import Path

RECORDINGS = {
    "SpinePhantomFreehand.igs.mha": "SpinePhantom.igs.mha",
    "BoneUltrasound_L14.igs.mha": "BoneUltrasound_L14.igs.mha",
}
KEEP = [0, 4, 8, 12, 16, 20]


def read(path):
    raw = path.read_bytes()
    marker = b"ElementDataFile = LOCAL\n"
    end = raw.index(marker) + len(marker)
    fields = {}
    for line in raw[:end].decode("latin-1").splitlines():
        if " = " in line:
            k, v = line.split(" = ", 1)
            fields[k.strip()] = v.strip()
    w, h, n = (int(x) for x in fields["DimSize"].split())
    data = raw[end:]
    if fields.get("CompressedData") == "True":
        data = zlib.decompress(data)
    frames = [data[k * w * h:(k + 1) * w * h] for k in range(n)]
    return fields, w, h, frames


def crop_box(w, h, frames):
    mean = [0.0] * (w * h)
    for f in frames:
        for i, g in enumerate(f):
            mean[i] += g
    n = len(frames)
    image = [m / n > 2.0 for m in mean]
    cols = [x for x in range(w) if sum(image[y * w + x] for y in range(h)) > h / 2]
    rows = [y for y in range(h) if sum(image[y * w:(y + 1) * w]) > w / 2]
    return min(cols), max(cols) + 1, min(rows), max(rows) + 1


def main(src, dst):
    dst.mkdir(parents=True, exist_ok=True)
    for name, out in RECORDINGS.items():
        fields, w, h, frames = read(src / name)
        x0, x1, y0, y1 = crop_box(w, h, frames)
        cw, ch = x1 - x0, y1 - y0
        pixels = b"".join(
            b"".join(frames[k][y * w + x0:y * w + x1] for y in range(y0, y1)) for k in KEEP
        )
        packed = zlib.compress(pixels, 9)
        header = [
            "ObjectType = Image",
            "NDims = 3",
            "AnatomicalOrientation = RAI",
            "BinaryData = True",
            "BinaryDataByteOrderMSB = False",
            "CenterOfRotation = 0 0 0",
            "CompressedData = True",
            f"CompressedDataSize = {len(packed)}",
            f"DimSize = {cw} {ch} {len(KEEP)}",
            "Kinds = domain domain list",
            "ElementSpacing = 1 1 1",
            "ElementType = MET_UCHAR",
            "Offset = 0 0 0",
            "TransformMatrix = 1 0 0 0 1 0 0 0 1",
            f"UltrasoundImageOrientation = {fields.get('UltrasoundImageOrientation', 'MF')}",
            "UltrasoundImageType = BRIGHTNESS",
        ]
        for j, k in enumerate(KEEP):
            for key in ("ProbeToTrackerTransform", "ProbeToTrackerTransformStatus", "Timestamp"):
                v = fields.get(f"Seq_Frame{k:04d}_{key}")
                if v is not None:
                    header.append(f"Seq_Frame{j:04d}_{key} = {v}")
            header.append(f"Seq_Frame{j:04d}_ImageStatus = OK")
        header.append("ElementDataFile = LOCAL")
        (dst / out).write_bytes(("\n".join(header) + "\n").encode("latin-1") + packed)
        print(f"{out}: frames {KEEP} of {name}, columns {x0}..{x1}, rows {y0}..{y1} ({cw}×{ch}), {len(packed)} bytes")


if __name__ == "__main__":
    main(Path(sys.argv[1]), Path(sys.argv[2]))
