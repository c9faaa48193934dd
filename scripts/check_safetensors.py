"""Reads a model.safetensors written by npf with the `safetensors` package (the reader PyTorch's
`safetensors.torch.load_file` uses) and checks names and shapes against model.json.

usage: python3 scripts/check_safetensors.py MODEL.safetensors MODEL.json
"""
import json
import sys

from safetensors.numpy import load_file

tensors = load_file(sys.argv[1])
meta = json.load(open(sys.argv[2]))
want = {name: tuple(shape) for name, shape in meta["tensors"]}
got = {name: tuple(t.shape) for name, t in tensors.items()}
if got != want:
    sys.exit(f"mismatch: {sorted(set(got.items()) ^ set(want.items()))}")
bad = [n for n, t in tensors.items() if str(t.dtype) != "float32" or not (abs(t) < 1e30).all()]
if bad:
    sys.exit(f"non-f32 or non-finite tensors: {bad}")
print(f"safetensors ok: {len(tensors)} tensors, {sum(t.size for t in tensors.values())} parameters")
