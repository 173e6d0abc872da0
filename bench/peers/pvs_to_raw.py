#!/usr/bin/env python3
"""Turns a paravol store (.pvs) into a headerless raw volume plus its JSON
sidecar (NAME.raw + NAME.json), the form the peers read.

paravol's CLI writes scenes only as stores (`paravol convert --scene capsid
OUT.pvs`), so this reader follows the store layout documented in
common/src/store/mod.rs: a 96-byte header, the name, zstd frames of the
stored cells' apron'd blocks, and a 40-byte-per-cell index at the end. Each
cell's interior (the block without its apron) is copied into place; constant
cells are filled with their value.

Invariant: the output voxels are the store's voxels bit for bit. The script
prints their SHA-256 (over the voxel bytes, as `paravol info` hashes them)
and, with --expect-sha256, fails unless it matches.
"""

import argparse
import hashlib
import json
import struct
import sys

import numpy as np
import zstandard

HEADER_BYTES = 96
ENTRY_BYTES = 40
APRON = 2
DTYPES = {1: np.dtype("<u1"), 2: np.dtype("<u2"), 3: np.dtype("<f4")}
DTYPE_NAMES = {1: "u8", 2: "u16", 3: "f32"}


def read_store(path):
    """Returns (voxels as a z, y, x array, spacing, dtype name)."""
    with open(path, "rb") as f:
        data = f.read()
    if data[:8] != b"PARAVOLS":
        sys.exit(f"{path}: not a paravol store (bad magic)")
    (version, header_bytes) = struct.unpack_from("<II", data, 8)
    if version != 1 or header_bytes != HEADER_BYTES:
        sys.exit(f"{path}: store version {version}, header {header_bytes}: this reader knows version 1")
    dims = struct.unpack_from("<3I", data, 16)
    spacing = struct.unpack_from("<3f", data, 28)
    (vtype, cell, apron, n_cells, index_offset) = struct.unpack_from("<IIIIQ", data, 40)
    if apron != APRON or vtype not in DTYPES:
        sys.exit(f"{path}: apron {apron} or voxel type {vtype} not understood")
    dtype = DTYPES[vtype]
    counts = [(d + cell - 1) // cell for d in dims]
    if counts[0] * counts[1] * counts[2] != n_cells:
        sys.exit(f"{path}: {n_cells} cells do not match dims {dims} and cell {cell}")
    side = cell + 2 * APRON
    block_bytes = side**3 * dtype.itemsize
    out = np.empty((dims[2], dims[1], dims[0]), dtype=dtype)
    dctx = zstandard.ZstdDecompressor()
    for cid in range(n_cells):
        off, length, kind, _lo, _hi, _sum, const_bits = struct.unpack_from(
            "<QIIffQI", data, index_offset + cid * ENTRY_BYTES
        )
        cx = cid % counts[0]
        cy = (cid // counts[0]) % counts[1]
        cz = cid // (counts[0] * counts[1])
        x0, y0, z0 = cx * cell, cy * cell, cz * cell
        x1, y1, z1 = min(x0 + cell, dims[0]), min(y0 + cell, dims[1]), min(z0 + cell, dims[2])
        if kind == 1:
            raw = struct.pack("<I", const_bits)[: dtype.itemsize]
            out[z0:z1, y0:y1, x0:x1] = np.frombuffer(raw, dtype=dtype)[0]
        elif kind == 0:
            block = dctx.decompress(data[off : off + length], max_output_size=block_bytes)
            if len(block) != block_bytes:
                sys.exit(f"{path}: cell {cid} decompresses to {len(block)} bytes, not {block_bytes}")
            b = np.frombuffer(block, dtype=dtype).reshape(side, side, side)
            out[z0:z1, y0:y1, x0:x1] = b[
                APRON : APRON + z1 - z0, APRON : APRON + y1 - y0, APRON : APRON + x1 - x0
            ]
        else:
            sys.exit(f"{path}: cell {cid} has unknown kind {kind}")
    return out, spacing, DTYPE_NAMES[vtype]


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("store", help="input .pvs")
    ap.add_argument("raw", help="output .raw (the .json sidecar goes beside it)")
    ap.add_argument("--expect-sha256", help="fail unless the voxels hash to this")
    args = ap.parse_args()
    vox, spacing, dtype_name = read_store(args.store)
    digest = hashlib.sha256(vox.tobytes()).hexdigest()
    if args.expect_sha256 and digest != args.expect_sha256:
        sys.exit(f"pvs_to_raw: voxels hash to {digest}, expected {args.expect_sha256}")
    vox.tofile(args.raw)
    sidecar = args.raw[:-4] + ".json" if args.raw.endswith(".raw") else args.raw + ".json"
    with open(sidecar, "w") as f:
        json.dump(
            {
                "dims": [vox.shape[2], vox.shape[1], vox.shape[0]],
                "dtype": dtype_name,
                "spacing": list(spacing),
                "sha256": digest,
            },
            f,
        )
        f.write("\n")
    print(f"pvs_to_raw: wrote {args.raw} ({vox.shape[2]}x{vox.shape[1]}x{vox.shape[0]} {dtype_name}), sha256 {digest}")


if __name__ == "__main__":
    main()
