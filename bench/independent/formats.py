"""Writers for the other volume formats paravol reads, for paravol's input
only (indep.py always reads the equivalent NRRD). Written from the public
format specifications and docs/conventions.md "Input volumes".
vol is indexed [x, y, z]; every file stores x fastest."""
import gzip
import json
import struct

import numpy as np

NIFTI_TYPES = {np.uint8: (2, 8), np.int16: (4, 16), np.float32: (16, 32), np.uint16: (512, 16)}
MRC_MODES = {np.int8: 0, np.int16: 1, np.float32: 2, np.uint16: 6}


def _bytes(vol, dtype, order="<"):
    return np.ascontiguousarray(vol.transpose(2, 1, 0)).astype(np.dtype(dtype).newbyteorder(order)).tobytes()


def write_nifti(path, vol, spacing, dtype=np.uint8, slope=0.0, inter=0.0, pixdim_sign=1.0, qform=0, sform=0):
    nx, ny, nz = vol.shape
    code, bitpix = NIFTI_TYPES[dtype]
    h = bytearray(348)
    struct.pack_into("<i", h, 0, 348)
    struct.pack_into("<8h", h, 40, 3, nx, ny, nz, 1, 1, 1, 1)
    struct.pack_into("<hh", h, 70, code, bitpix)
    struct.pack_into("<8f", h, 76, 1.0, pixdim_sign * spacing[0], spacing[1], spacing[2], 0, 0, 0, 0)
    struct.pack_into("<f", h, 108, 352.0)  # vox_offset
    struct.pack_into("<ff", h, 112, slope, inter)
    struct.pack_into("<hh", h, 252, qform, sform)
    if sform:
        struct.pack_into("<4f", h, 280, spacing[0], 0, 0, 0)
        struct.pack_into("<4f", h, 296, 0, spacing[1], 0, 0)
        struct.pack_into("<4f", h, 312, 0, 0, spacing[2], 0)
    h[344:348] = b"n+1\x00"
    data = bytes(h) + b"\x00" * 4 + _bytes(vol, dtype)
    if path.endswith(".gz"):
        data = gzip.compress(data)
    with open(path, "wb") as f:
        f.write(data)


def write_mrc(path, vol, spacing, dtype=np.float32, axis_order=(1, 2, 3)):
    """axis_order = (mapc, mapr, maps): which axis of the map runs along the
    file's columns, rows and sections. (1, 2, 3) is the usual x, y, z."""
    # file dims along columns, rows, sections
    perm = [a - 1 for a in axis_order]
    fvol = vol.transpose(perm)  # [c, r, s]
    nc, nr, ns = fvol.shape
    h = bytearray(1024)
    struct.pack_into("<3i", h, 0, nc, nr, ns)
    struct.pack_into("<i", h, 12, MRC_MODES[dtype])
    dims_xyz = vol.shape
    struct.pack_into("<3i", h, 28, *dims_xyz)  # mx, my, mz
    struct.pack_into("<3f", h, 40, *(dims_xyz[i] * spacing[i] for i in range(3)))  # cella
    struct.pack_into("<3f", h, 52, 90.0, 90.0, 90.0)
    struct.pack_into("<3i", h, 64, *axis_order)
    struct.pack_into("<3f", h, 76, float(vol.min()), float(vol.max()), float(vol.mean()))
    struct.pack_into("<i", h, 88, 1)  # ispg
    h[208:212] = b"MAP "
    h[212:216] = b"\x44\x44\x00\x00"
    data = np.ascontiguousarray(fvol.transpose(2, 1, 0)).astype(np.dtype(dtype).newbyteorder("<")).tobytes()
    with open(path, "wb") as f:
        f.write(bytes(h) + data)


def write_nrrd_variant(path, vol, spacing, ntype="uint8", dtype=np.uint8, encoding="raw", endian="little",
                       directions=False, detached=False):
    nx, ny, nz = vol.shape
    order = "<" if endian == "little" else ">"
    data = _bytes(vol, dtype, order)
    if encoding == "gzip":
        data = gzip.compress(data)
    lines = ["NRRD0004", f"type: {ntype}", "dimension: 3", f"sizes: {nx} {ny} {nz}"]
    if directions:
        lines += ["space: left-posterior-superior",
                  f"space directions: ({spacing[0]},0,0) (0,{spacing[1]},0) (0,0,{spacing[2]})",
                  "space origin: (0,0,0)"]
    else:
        lines.append(f"spacings: {spacing[0]} {spacing[1]} {spacing[2]}")
    lines += [f"encoding: {encoding}", f"endian: {endian}"]
    if detached:
        raw = path[:-5] + (".raw.gz" if encoding == "gzip" else ".raw")
        lines.append("data file: " + raw.rsplit("/", 1)[-1])
        with open(raw, "wb") as f:
            f.write(data)
        with open(path, "w") as f:
            f.write("\n".join(lines) + "\n")
    else:
        with open(path, "wb") as f:
            f.write(("\n".join(lines) + "\n\n").encode())
            f.write(data)


def write_raw_json(raw_path, vol, spacing, dtype_name, dtype, endian="little"):
    """docs/conventions.md, Input volumes: NAME.raw (headerless, x fastest)
    beside NAME.json with dims, dtype, spacing and endian."""
    with open(raw_path, "wb") as f:
        f.write(_bytes(vol, dtype, "<" if endian == "little" else ">"))
    with open(raw_path[:-4] + ".json", "w") as f:
        json.dump({"dims": list(vol.shape), "dtype": dtype_name, "spacing": list(spacing), "endian": endian}, f)
