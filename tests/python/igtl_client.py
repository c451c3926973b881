"""An OpenIGTLink client made of pyigtl's own message classes (an independent decoder):
connects to HOST PORT (saying "igtl-client: connected"), reads messages until the server
closes, checks each body's CRC, and writes what it decoded to OUT_JSON. For
tests/igtl_replay.rs and tests/igtl_chain.rs.

usage: python igtl_client.py HOST PORT OUT_JSON
"""
import json
import socket
import struct
import sys

import numpy as np
import pyigtl
from pyigtl.messages import CRC64, MessageBase

host, port, out = sys.argv[1], int(sys.argv[2]), sys.argv[3]
s = socket.create_connection((host, port), timeout=60)
print("igtl-client: connected", flush=True)
f = s.makefile("rb")
messages = []
while True:
    header = f.read(MessageBase.IGTL_HEADER_SIZE)
    if len(header) == 0:
        break
    fields = MessageBase.parse_header(header)
    body = f.read(fields["body_size"])
    if len(body) != fields["body_size"]:
        raise SystemExit("truncated body")
    crc_ok = CRC64(body) == struct.unpack("> Q", header[50:58])[0]
    msg = MessageBase.create_message(fields["message_type"])
    entry = {"type": fields["message_type"], "device": fields["device_name"],
             "timestamp": fields["timestamp"], "version": fields["header_version"], "crc_ok": crc_ok}
    if msg is not None:
        msg.unpack(fields, body)
        entry["metadata"] = dict(msg.metadata)
        if fields["message_type"] == "IMAGE":
            m = np.asarray(msg.ijk_to_world_matrix, dtype=np.float64)
            entry["shape"] = list(msg.image.shape)
            entry["spacing"] = [float(np.linalg.norm(m[0:3, k])) for k in range(3)]
            entry["origin"] = [float(v) for v in m[0:3, 3]]
            entry["pixels_sum"] = int(msg.image.astype(np.int64).sum())
        elif fields["message_type"] == "TRANSFORM":
            entry["matrix"] = np.asarray(msg.matrix, dtype=np.float64).tolist()
        elif fields["message_type"] == "STRING":
            entry["string"] = msg.string
    messages.append(entry)
with open(out, "w") as o:
    json.dump(messages, o)
