#!/usr/bin/env python3
"""Summarise a .npy array as JSON: shape, dtype, finite count, min, max, mean and a histogram.

The `ci` study runs it as a command step on the navigation function (pipeline.ron,
`navfn_summary`): an outside tool reading a stage's output, keyed and cached like a stage.
Standard library only (CI runs it before anything is pip-installed); the output is a function
of the input bytes alone (math.fsum is exactly rounded, so the mean does not depend on order).

Usage: npy_summary.py IN.npy OUT.json [--bins N]
"""
import argparse
import array
import ast
import json
import math
import struct
import sys

TYPES = {"<f4": "f", "<f8": "d", "|u1": "B", "<i4": "i"}


def read_npy(path):
    with open(path, "rb") as f:
        data = f.read()
    if data[:6] != b"\x93NUMPY":
        sys.exit(f"{path}: not a .npy file")
    major = data[6]
    if major == 1:
        (hlen,), start = struct.unpack("<H", data[8:10]), 10
    else:
        (hlen,), start = struct.unpack("<I", data[8:12]), 12
    header = ast.literal_eval(data[start : start + hlen].decode("latin1"))
    if header["descr"] not in TYPES or header["fortran_order"]:
        sys.exit(f"{path}: unsupported dtype {header['descr']} (supported: {', '.join(TYPES)})")
    values = array.array(TYPES[header["descr"]])
    values.frombytes(data[start + hlen :])
    if sys.byteorder != "little":
        values.byteswap()
    return header["descr"], list(header["shape"]), values


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("input")
    ap.add_argument("output")
    ap.add_argument("--bins", type=int, default=8)
    a = ap.parse_args()
    if a.bins < 1:
        sys.exit(f"--bins must be at least 1, got {a.bins}")
    dtype, shape, values = read_npy(a.input)
    finite = [float(v) for v in values if math.isfinite(v)]
    summary = {"dtype": dtype, "shape": shape, "count": len(values), "finite": len(finite)}
    if finite:
        lo, hi = min(finite), max(finite)
        width = (hi - lo) / a.bins or 1.0
        hist = [0] * a.bins
        for v in finite:
            hist[min(int((v - lo) / width), a.bins - 1)] += 1
        summary.update(min=lo, max=hi, mean=math.fsum(finite) / len(finite), histogram=hist)
    with open(a.output, "w") as f:
        json.dump(summary, f, indent=1, sort_keys=True)
        f.write("\n")
    print(f"{a.input}: {len(finite)} of {len(values)} finite")


if __name__ == "__main__":
    main()
