"""Writes OpenIGTLink messages encoded by pyigtl (an independent implementation) into
OUT_DIR, one file each, with what they hold in OUT_DIR/golden.json, for tests/igtl_golden.rs.

usage: python pyigtl_golden.py OUT_DIR
"""
import json
import os
import sys

import numpy as np
import pyigtl

out = sys.argv[1]
cases = []


def save(name, msg, fields):
    data = msg.pack()
    with open(os.path.join(out, name + ".igtl"), "wb") as f:
        f.write(data)
    fields.update({"file": name + ".igtl", "header_version": msg.header_version,
                   "device_name": msg.device_name, "timestamp": msg.timestamp})
    cases.append(fields)


rng = np.random.default_rng(7)
for version in (1, 2):
    # A B-mode frame: 8-bit, 64 wide, 48 tall, spacing 0.1148 mm, as PlusServer sends.
    pixels = rng.integers(0, 256, size=(1, 48, 64), dtype=np.uint8)
    ijk = np.array([[0.1148, 0, 0, -3.5], [0, 0.1148, 0, 2.25], [0, 0, 1.0, 0], [0, 0, 0, 1]])
    img = pyigtl.ImageMessage(pixels, ijk_to_world_matrix=ijk, device_name="Image_Reference",
                              timestamp=1700000000.125)
    img.header_version = version
    if version == 2:
        img.metadata = {"phase": "12", "cycle": "1"}
    save(f"image_v{version}", img, {"type": "IMAGE", "size": [64, 48, 1],
                                     "spacing": [0.1148, 0.1148, 1.0],
                                     "pixels_sum": int(pixels.astype(np.int64).sum()),
                                     "metadata": img.metadata if version == 2 else {}})
    m = np.array([[0.0, -1.0, 0.0, 224.74], [1.0, 0.0, 0.0, -206.98],
                  [0.0, 0.0, 1.0, -2230.78], [0, 0, 0, 1]])
    tr = pyigtl.TransformMessage(m, device_name="ProbeToTracker", timestamp=1700000000.5)
    tr.header_version = version
    if version == 2:
        tr.metadata = {"TransformStatus": "OK"}
    save(f"transform_v{version}", tr, {"type": "TRANSFORM", "matrix": m.tolist(),
                                       "metadata": tr.metadata if version == 2 else {}})
    st = pyigtl.StringMessage("CR 0.210 mm, TRE 0.228 mm", device_name="SonocalCycle",
                              timestamp=1700000001.0)
    st.header_version = version
    save(f"string_v{version}", st, {"type": "STRING", "text": st.string, "metadata": {}})

with open(os.path.join(out, "golden.json"), "w") as f:
    json.dump(cases, f)
