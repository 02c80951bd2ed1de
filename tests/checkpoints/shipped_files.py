"""Reading a shipped file's safetensors header without torch (the tests of checkpoints/)."""

import json
import struct


def safetensors_header(path):
    """The JSON header of a safetensors file, its "__metadata__" included."""
    with open(path, "rb") as f:
        n = struct.unpack("<Q", f.read(8))[0]
        return json.loads(f.read(n))
