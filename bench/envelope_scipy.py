#!/usr/bin/env python3
"""SciPy baseline for the envelope benchmark: what a researcher would write.

4th-order Butterworth bandpass 5-10 MHz applied forwards and backwards (sosfiltfilt), then
scipy.signal.hilbert, then the magnitude, on full 127 x 3818 int16 frames, on one core.

    python3 bench/envelope_scipy.py FRAME.i16 [--vectors 127] [--samples 3818] [--repeat 20]

FRAME.i16 holds one frame of little-endian int16 samples, vector after vector (the benchmark
`cargo bench --bench envelope` writes it and runs this script). Prints one JSON object.
"""
import argparse
import json
import os
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402
from scipy import signal  # noqa: E402


def envelope(frame, sos):
    x = frame.astype(np.float64)
    y = signal.sosfiltfilt(sos, x, axis=1)
    return np.abs(signal.hilbert(y, axis=1))


def main():
    p = argparse.ArgumentParser()
    p.add_argument("frame")
    p.add_argument("--vectors", type=int, default=127)
    p.add_argument("--samples", type=int, default=3818)
    p.add_argument("--fs", type=float, default=66.67e6)
    p.add_argument("--repeat", type=int, default=20)
    a = p.parse_args()
    frame = np.fromfile(a.frame, dtype="<i2").reshape(a.vectors, a.samples)
    sos = signal.butter(4, [5e6, 10e6], btype="bandpass", fs=a.fs, output="sos")
    envelope(frame, sos)  # warm-up
    times = []
    for _ in range(a.repeat):
        t = time.perf_counter()
        env = envelope(frame, sos)
        times.append(time.perf_counter() - t)
    ms = 1e3 * float(np.median(times))
    print(json.dumps({
        "baseline": "scipy sosfiltfilt(butter 4, 5-10 MHz) + hilbert + abs",
        "scipy": __import__("scipy").__version__,
        "numpy": np.__version__,
        "ms_per_frame": ms,
        "frames_per_s": 1e3 / ms,
        "repeat": a.repeat,
        "checksum": float(env.sum()),
    }))


if __name__ == "__main__":
    main()
