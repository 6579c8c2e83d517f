"""An OpenIGTLink client of the daemon's server, as 3D Slicer's users script one with pyigtl.

Three clients connect to 127.0.0.1:PORT: pyigtl's own OpenIGTLinkClient (which keeps the latest
message of each device, as Slicer shows it), a raw socket whose every message pyigtl's classes
parse — its CRC-64 checked with pyigtl's CRC64 — and a stalled one that never reads (a tiny
receive buffer): the server must go on for the others. Reads until the server closes, then prints
one JSON object: every TRANSFORM's matrix by device, in order; every IMAGE's matrix, size and
whether its pixels equal the B-mode frame of the same index in SEQUENCE (SimpleITK) within 1;
the STATUS messages; the CRC failures; what pyigtl's client received.

usage: igtl_client.py PORT SEQUENCE.igs.mha"""
import json
import socket
import struct
import sys
import time

import numpy as np
import pyigtl
import SimpleITK as sitk
from pyigtl.messages import CRC64, MessageBase

port = int(sys.argv[1])
frames = sitk.GetArrayFromImage(sitk.ReadImage(sys.argv[2]))  # (n, h, w)


def connect(rcvbuf=None):
    deadline = time.time() + 30
    while True:
        s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        if rcvbuf:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
        try:
            s.connect(("127.0.0.1", port))
            return s
        except OSError:
            s.close()
            if time.time() > deadline:
                raise
            time.sleep(0.05)


raw = connect()
stalled = connect(rcvbuf=4096)
slicer = pyigtl.OpenIGTLinkClient(host="127.0.0.1", port=port)
print("connected", file=sys.stderr, flush=True)


def read(n):
    b = b""
    while len(b) < n:
        c = raw.recv(n - len(b))
        if not c:
            return None
        b += c
    return b


out = {"transforms": {}, "images": [], "statuses": [], "crc_failures": 0, "header_versions": []}
while True:
    header = read(58)
    if header is None:
        break
    fields = MessageBase.parse_header(header)
    body = read(fields["body_size"])
    if body is None:
        break
    if CRC64(body) != struct.unpack(">Q", header[50:58])[0]:
        out["crc_failures"] += 1
    version = struct.unpack(">H", header[:2])[0]
    if version not in out["header_versions"]:
        out["header_versions"].append(version)
    kind, device = fields["message_type"], fields["device_name"]
    if kind == "STATUS":
        # pyigtl has no STATUS class: code, subcode, error name, message (after the extended
        # header, before the metadata).
        ext = struct.unpack(">H", body[:2])[0]
        content = body[ext:]
        code = struct.unpack(">H", content[:2])[0]
        text = content[30:].split(b"\0")[0].decode()
        out["statuses"].append({"code": code, "text": text})
        continue
    message = MessageBase.create_message(kind)
    message.unpack(fields, body)
    if kind == "TRANSFORM":
        out["transforms"].setdefault(device, []).append(message.matrix.tolist())
    elif kind == "IMAGE":
        k = len(out["images"])
        pixels = message.image[0]
        same = k < len(frames) and pixels.shape == frames[k].shape
        diff = int(np.abs(pixels.astype(int) - frames[k].astype(int)).max()) if same else None
        out["images"].append({
            "device": device,
            "size": list(pixels.shape),
            "matrix": message.ijk_to_world_matrix.tolist(),
            "coordinates": message.world_coordinate_system,
            "max_pixel_difference": diff,
        })
latest = {m.device_name: type(m).__name__ for m in slicer.get_latest_messages()}
out["pyigtl_client"] = latest
slicer.stop()
stalled.close()
print(json.dumps(out))
