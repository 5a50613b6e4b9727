#!/usr/bin/env python3
"""Fork an LSTM checkpoint whose heads read h_t into one whose heads read [o_t ; h_t].

    python3 tools/lstm_obs_heads_fork.py SRC_STEM DST_STEM

SRC_STEM is a checkpoint stem (`runs/<run>/ckpt/vNNNNNN`) with its train state; DST_STEM gets
the same checkpoint with `policy.heads = "obs_pooled"`: the first layer of the policy and the
value head (`actor.0.weight`, `critic.0.weight`, `[hidden, H]`) gains 48 input columns in front
(the heads read o_t then h_t) set to zero, and so do their Adam moments. The forked model
computes exactly the actions and values of the source, and its heads can learn to read o_t
from the first update on (the new columns get a gradient). The env state (`.envs`) is copied
as it is: it holds the LSTM's (h, c), which the fork does not change. Both CRC-32s are
recomputed. Pure Python (no numpy): the safetensors files are rewritten tensor by tensor.

The run's `config.toml` must then say `heads = "obs_pooled"` under `[model]`, as the build
writes it, for `dynamite train --resume` to accept it; since the `lstm` preset's heads are
256-256-128, the resume command also needs `--set 'model.head_layers=[128]'`.
"""

import json
import shutil
import struct
import sys
import zlib

WIDENED = ("actor.0.weight", "critic.0.weight")


def read_safetensors(path):
    data = open(path, "rb").read()
    (n,) = struct.unpack("<Q", data[:8])
    header = json.loads(data[8 : 8 + n])
    body = data[8 + n :]
    meta = header.pop("__metadata__", None)
    tensors = {}
    for name, info in header.items():
        assert info["dtype"] == "F32", f"{name}: {info['dtype']}"
        start, end = info["data_offsets"]
        tensors[name] = (info["shape"], body[start:end])
    return tensors, meta


def write_safetensors(path, tensors, meta):
    header, chunks, offset = {}, [], 0
    for name in sorted(tensors):
        shape, raw = tensors[name]
        header[name] = {"dtype": "F32", "shape": shape, "data_offsets": [offset, offset + len(raw)]}
        chunks.append(raw)
        offset += len(raw)
    if meta is not None:
        header["__metadata__"] = meta
    text = json.dumps(header, separators=(",", ":")).encode()
    text += b" " * (-len(text) % 8)
    data = struct.pack("<Q", len(text)) + text + b"".join(chunks)
    open(path, "wb").write(data)
    return data


def widen(shape, raw, obs_dim):
    """`[rows, cols]` -> `[rows, obs_dim + cols]`, the new columns first and zero."""
    rows, cols = shape
    zeros = b"\0" * (4 * obs_dim)
    out = b"".join(zeros + raw[4 * cols * r : 4 * cols * (r + 1)] for r in range(rows))
    return [rows, obs_dim + cols], out


def main(src, dst):
    meta = json.load(open(src + ".json"))
    policy = meta["policy"]
    assert policy["kind"] == "lstm", policy["kind"]
    assert policy.get("heads") in (None, "pooled"), policy.get("heads")
    obs_dim = policy["obs_dim"]

    weights, wmeta = read_safetensors(src + ".safetensors")
    for name in WIDENED:
        weights[name] = widen(*weights[name], obs_dim)
    wbytes = write_safetensors(dst + ".safetensors", weights, wmeta)
    policy["heads"] = "obs_pooled"
    meta["weights_crc32"] = zlib.crc32(wbytes)
    open(dst + ".json", "w").write(json.dumps(meta))

    moments, mmeta = read_safetensors(src + ".train.safetensors")
    for name in WIDENED:
        for kind in ("m", "v"):
            key = f"{kind}.{name}"
            moments[key] = widen(*moments[key], obs_dim)
    mbytes = write_safetensors(dst + ".train.safetensors", moments, mmeta)
    state = json.load(open(src + ".train.json"))
    state["moments_crc32"] = zlib.crc32(mbytes)
    open(dst + ".train.json", "w").write(json.dumps(state))

    for ext in (".envs", ".envs.bin"):
        try:
            shutil.copyfile(src + ext, dst + ext)
        except FileNotFoundError:
            pass
    print(f"{dst}: heads obs_pooled, {', '.join(WIDENED)} widened by {obs_dim} zero columns")


if __name__ == "__main__":
    if len(sys.argv) != 3:
        sys.exit(__doc__)
    main(sys.argv[1], sys.argv[2])
