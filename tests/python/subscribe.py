"""A cart service written in Python: subscribes to the daemon's pose (or status, envelope) stream
with the iceoryx2 Python package and python/freehand_pose.py, and prints NDJSON.

    subscribe.py PREFIX STREAM --seconds S [--sleep S]

--sleep makes it a slow subscriber (it sleeps between reads)."""

import argparse
import json
import os
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "..", "python"))
import freehand_pose  # noqa: E402


def main():
    p = argparse.ArgumentParser()
    p.add_argument("prefix")
    p.add_argument("stream")
    p.add_argument("--seconds", type=float, required=True)
    p.add_argument("--sleep", type=float, default=0.0)
    a = p.parse_args()
    end = time.monotonic() + a.seconds
    sub = None
    while sub is None:
        try:
            sub = freehand_pose.Subscription(a.prefix, a.stream)
        except Exception as e:  # the daemon has not created its services yet
            if time.monotonic() > end:
                sys.exit(f"{a.prefix}/{a.stream}: {e}")
            time.sleep(0.05)
    print(json.dumps({"subscribed": True}), flush=True)
    while time.monotonic() < end:
        for item in sub.receive(timeout_s=0.1):
            if a.stream == "envelope":
                header, values = item
                v = {"header": freehand_pose.as_dict(header), "values": len(values)}
            else:
                v = freehand_pose.as_dict(item)
            print(json.dumps(v), flush=True)
        if a.sleep:
            time.sleep(a.sleep)
    sub.close()


if __name__ == "__main__":
    main()
