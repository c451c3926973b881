"""An acquisition process in Python feeding `sonocal serve`, as `sonocal acquire` does: a
dataset folder's frames and tracker samples published in time order on the live services
(docs/python.md). A real process would take them from a frame grabber and a tracker SDK; the
publishing calls are the same.

usage: python acquire.py DATASET [--service P] [--rate real|max|FACTOR]

Needs: iceoryx2 (PyPI, 0.10), Pillow (to read the dataset's frames); python/ on sys.path (this
script adds it when run from the source tree).
"""
import argparse
import csv
import json
import math
import os
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from PIL import Image  # noqa: E402

import sonocal_ipc  # noqa: E402


def ns(t):
    """Seconds as whole nanoseconds, rounded half away from zero as the engine rounds them."""
    return int(math.floor(t * 1e9 + 0.5))


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("dataset")
    ap.add_argument("--service", default="sonocal")
    ap.add_argument("--rate", default="real", help="real, max, or a speed-up factor")
    a = ap.parse_args()
    speed = None if a.rate == "max" else (1.0 if a.rate == "real" else float(a.rate))

    with open(os.path.join(a.dataset, "dataset.json")) as f:
        meta = json.load(f)
    w, h = meta["image"]["width"], meta["image"]["height"]
    events = []
    with open(os.path.join(a.dataset, "poses.csv")) as f:
        for r in csv.DictReader(f):
            q = tuple(float(r[k]) for k in ("qw", "qx", "qy", "qz"))
            tr = tuple(float(r[k]) for k in ("tx", "ty", "tz"))
            events.append((float(r["timestamp_s"]), 0, ("pose", int(r["sequence"]), q, tr)))
    with open(os.path.join(a.dataset, "frames.csv")) as f:
        for r in csv.DictReader(f):
            events.append((float(r["timestamp_s"]), 1,
                           ("frame", int(r["sequence"]), int(r["frame"]), r["file"])))
    # In time order; at one instant the tracker sample first, as `sonocal acquire` has it.
    events.sort(key=lambda e: (e[0], e[1]))

    stack = sonocal_ipc.Acquisition(a.service, w, h, role="sonocal-acquire-py")
    start = time.monotonic()
    t0 = events[0][0] if events else 0.0
    sent = 0
    try:
        for t, _, e in events:
            if speed is not None:
                wait = (t - t0) / speed - (time.monotonic() - start)
                if wait > 0:
                    time.sleep(wait)
            if e[0] == "pose":
                _, seq, q, tr = e
                stack.publish_pose(seq, ns(t), q, tr)
            else:
                _, seq, frame, path = e
                img = Image.open(os.path.join(a.dataset, path))
                if img.mode != "L" or img.size != (w, h):
                    raise SystemExit(f"{path}: {img.mode} {img.size[0]}x{img.size[1]}, "
                                     f"the dataset's frames are 8-bit grey {w}x{h}")
                stack.publish_frame(seq, frame, ns(t), img.tobytes())
            sent += 1
        # A sample lives in the publisher's memory until taken: stay a moment.
        time.sleep(0.5)
    except KeyboardInterrupt:
        pass
    finally:
        stack.close()
    print(f"acquire.py: {sent} samples in {time.monotonic() - start:.2f} s", file=sys.stderr)


if __name__ == "__main__":
    main()
