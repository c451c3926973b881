#!/usr/bin/env python3
"""Times OpenCV's ORB and FAST on one core, to compare with `cargo bench --bench cpu`.

Usage: python3 scripts/opencv_orb_timing.py [IMAGE ...]
Set up once (never a dependency of the engine):
    python3 -m venv .venv-opencv && .venv-opencv/bin/pip install opencv-python-headless
    .venv-opencv/bin/python scripts/opencv_orb_timing.py tests/data/orb/speckle_a.png
"""
import sys
import time

import cv2

cv2.setNumThreads(1)


def timed(fn, repeats=10, inner=20):
    """(best, median) milliseconds per call over `repeats` runs of `inner` calls."""
    runs = []
    for _ in range(repeats):
        t = time.perf_counter()
        for _ in range(inner):
            fn()
        runs.append((time.perf_counter() - t) / inner * 1e3)
    runs.sort()
    return runs[0], runs[len(runs) // 2]


def main():
    images = sys.argv[1:] or ["tests/data/orb/speckle_a.png"]
    print(f"OpenCV {cv2.__version__}, threads {cv2.getNumThreads()}")
    for path in images:
        img = cv2.imread(path, cv2.IMREAD_GRAYSCALE)
        if img is None:
            sys.exit(f"{path}: cannot read")
        for n in (10, 500):
            orb = cv2.ORB_create(nfeatures=n)
            best, med = timed(lambda: orb.detectAndCompute(img, None))
            print(f"{path} {img.shape[1]}x{img.shape[0]} ORB nfeatures={n}: best {best:.2f} ms, median {med:.2f} ms")
        fast = cv2.FastFeatureDetector_create(threshold=20, nonmaxSuppression=True)
        best, med = timed(lambda: fast.detect(img))
        print(f"{path} FAST t=20 nms: best {best:.2f} ms, median {med:.2f} ms")


if __name__ == "__main__":
    main()
