"""A tracked-ultrasound server made of pyigtl (an independent OpenIGTLink implementation):
pyigtl's own OpenIGTLinkServer streams IMAGE and TRANSFORM messages, as PlusServer does,
paced at their timestamps. For tests/igtl_chain.rs.

usage: python igtl_server.py WIRE_JSON FRAMES_RAW [--port P] [--speed X]
                             [--from K] [--crash-after N] [--header-version 1|2]

WIRE_JSON: {"width", "height", "spacing": [su, sv], "events": [...]}, each event
  {"type": "IMAGE", "t", "sequence", "frame", "index"} (index: the frame's place in FRAMES_RAW,
  width x height bytes each) or {"type": "TRANSFORM", "t", "sequence", "matrix": 4x4 rows}.
Prints "igtl-server: listening on PORT" and, once done, "igtl-server: sent N"; with
--crash-after N it ends abruptly (os._exit) after N events, as a crashed server would;
--from K starts at event K (a restarted server, the events between lost).
"""
import argparse
import json
import os
import sys
import time

import numpy as np
import pyigtl

ap = argparse.ArgumentParser()
ap.add_argument("wire")
ap.add_argument("raw")
ap.add_argument("--port", type=int, default=0)
ap.add_argument("--speed", type=float, default=1.0)
ap.add_argument("--from", dest="start", type=int, default=0)
ap.add_argument("--crash-after", type=int, default=None)
ap.add_argument("--header-version", type=int, default=2)
a = ap.parse_args()

with open(a.wire) as f:
    wire = json.load(f)
w, h = wire["width"], wire["height"]
su, sv = wire["spacing"]
frames = np.fromfile(a.raw, dtype=np.uint8).reshape(-1, h, w)
events = wire["events"][a.start:]

server = pyigtl.OpenIGTLinkServer(port=a.port, local_server=True)
print(f"igtl-server: listening on {server.server_address[1]}", flush=True)
while not server.is_connected():
    time.sleep(0.01)

# pyigtl truncates a timestamp to whole nanoseconds: half a nanosecond more makes it carry
# the dataset's own.
HALF_NS = 0.5e-9


def message(e):
    if e["type"] == "IMAGE":
        # pyigtl's axes are (k, j, i); pixel (0, 0) at the origin, the spacing on the axes.
        ijk = np.diag([su, sv, 1.0, 1.0])
        m = pyigtl.ImageMessage(frames[e["index"]][np.newaxis, :, :], ijk_to_world_matrix=ijk,
                                timestamp=e["t"] + HALF_NS, device_name="Image_Reference")
        m.metadata = {"SonocalSequence": str(e["sequence"]), "SonocalFrame": str(e["frame"])}
    else:
        m = pyigtl.TransformMessage(np.array(e["matrix"]), timestamp=e["t"] + HALF_NS,
                                    device_name="ProbeToTracker")
        m.metadata = {"SonocalSequence": str(e["sequence"])}
    m.header_version = a.header_version
    if a.header_version < 2:
        m.metadata = {}
    return m


start = time.monotonic()
t0 = wire["events"][0]["t"]
sent = 0
k = 0
while k < len(events):
    due = (events[k]["t"] - t0) / a.speed
    wait = due - (time.monotonic() - start)
    if wait > 0:
        time.sleep(wait)
    # Everything due now goes out together (pyigtl's queue holds 100 and its thread sends
    # every 10 ms): queued, then waited for.
    now = time.monotonic() - start
    batch = []
    while k < len(events) and (events[k]["t"] - t0) / a.speed <= now + 1e-3 and len(batch) < 50:
        batch.append(events[k])
        k += 1
    for i, e in enumerate(batch):
        server.send_message(message(e), wait=(i == len(batch) - 1))
        sent += 1
        if a.crash_after is not None and sent >= a.crash_after:
            time.sleep(0.05)
            print(f"igtl-server: crashing after {sent}", flush=True)
            os._exit(3)
print(f"igtl-server: sent {sent}", flush=True)
time.sleep(0.5)
server.stop()
sys.exit(0)
