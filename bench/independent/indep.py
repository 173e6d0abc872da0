#!/usr/bin/env python3
"""An independent f64 renderer for paravol, written from docs/conventions.md.

EVERY RENDERING RULE HERE COMES FROM docs/conventions.md (the section is named
next to each rule). Nothing is copied from paravol's Rust code: the preset
control points and the label colours are the docs' tables, transcribed. Only
the command-line flag names and the path-file keys (`start_deg`, `step_deg`,
`elevation_deg`, `distance`, `frames`, `axis`) come from `paravol render
--help`, `--print-job` and README.md. Where the docs leave a rule open, the
choice made here is marked "NOT IN THE DOCS" (see README.md).

It is the f64 reference the docs describe, not the fast path: the transfer
function is evaluated exactly per sample (no 4096-knot lookup table), in f64,
with no cells and no f32 (docs: Transfer function, "The lookup table"; Ties
in f32). compare.py compares its PNGs with paravol's.

Usage (a subset of `paravol render`'s flags, same meanings):

    indep.py --input VOL.nrrd [--tf PRESET|FILE.toml] [--image WxH]
             [--frames N] [--orbit-step DEG] [--orbit-start DEG] [--axis x|y|z]
             [--elevation DEG] [--projection ortho|perspective] [--zoom Z]
             [--framing sphere|extent] [--interp nearest|trilinear]
             [--step VOXELS] [--shading on|off] [--early-termination T]
             [--path FILE.toml] [--quality exact|preclassified|quantised] --out DIR

It reads NRRD only (compare.py gives it the NRRD equivalent of every other
format). Frames are written as DIR/frame_NNNN.png (docs: Output images) and
DIR/frame_NNNN.npy (the float RGB image, before quantisation).
"""
import argparse
import math
import os
import struct
import tomllib
import zlib

import numpy as np

# --------------------------------------------------------------------------
# Volume input: NRRD (attached, raw or gzip), the format this bench writes.
# --------------------------------------------------------------------------

NRRD_TYPES = {
    "uchar": np.uint8, "uint8": np.uint8, "unsigned char": np.uint8, "uint8_t": np.uint8,
    "signed char": np.int8, "int8": np.int8, "int8_t": np.int8,
    "ushort": np.uint16, "uint16": np.uint16, "unsigned short": np.uint16, "uint16_t": np.uint16,
    "short": np.int16, "int16": np.int16, "int16_t": np.int16,
    "float": np.float32, "double": np.float64,
}


def read_nrrd(path):
    with open(path, "rb") as f:
        raw = f.read()
    sep = raw.find(b"\n\n")
    header = raw[:sep].decode("ascii").splitlines()
    data = raw[sep + 2:]
    fields = {}
    for line in header[1:]:
        if line.startswith("#") or ":" not in line:
            continue
        k, v = line.split(":", 1)
        fields[k.strip()] = v.strip()
    dims = [int(x) for x in fields["sizes"].split()]
    dtype = np.dtype(NRRD_TYPES[fields["type"]])
    if fields.get("endian", "little") == "big":
        dtype = dtype.newbyteorder(">")
    else:
        dtype = dtype.newbyteorder("<")
    if fields.get("encoding", "raw") in ("gzip", "gz"):
        data = zlib.decompress(data, 16 + zlib.MAX_WBITS)
    spacing = [1.0, 1.0, 1.0]
    if "spacings" in fields:
        spacing = [float(x) for x in fields["spacings"].split()]
    elif "space directions" in fields:
        vecs = fields["space directions"].replace(")", "").split("(")[1:]
        spacing = [float(np.linalg.norm([float(c) for c in v.split(",")])) for v in vecs]
    n = dims[0] * dims[1] * dims[2]
    arr = np.frombuffer(data[: n * dtype.itemsize], dtype=dtype).astype(np.float64)
    # x fastest: index [z, y, x] in C order; we keep [x, y, z] by transposing.
    vol = arr.reshape(dims[2], dims[1], dims[0]).transpose(2, 1, 0).copy()
    return vol, np.array(spacing, dtype=np.float64)


def write_nrrd(path, vol_xyz, spacing, nrrd_type="uint8", dtype=np.uint8):
    """vol_xyz is indexed [x, y, z]; written x fastest."""
    nx, ny, nz = vol_xyz.shape
    hdr = (
        "NRRD0004\n"
        f"type: {nrrd_type}\n"
        "dimension: 3\n"
        f"sizes: {nx} {ny} {nz}\n"
        f"spacings: {spacing[0]!r} {spacing[1]!r} {spacing[2]!r}\n"
        "encoding: raw\n"
        "endian: little\n"
        "\n"
    )
    data = np.ascontiguousarray(vol_xyz.transpose(2, 1, 0)).astype(np.dtype(dtype).newbyteorder("<"))
    with open(path, "wb") as f:
        f.write(hdr.encode("ascii"))
        f.write(data.tobytes())


# --------------------------------------------------------------------------
# PNG (8-bit RGB) writer and reader, pure Python + zlib.
# --------------------------------------------------------------------------

def write_png(path, rgb8):
    h, w, _ = rgb8.shape
    raw = b"".join(b"\x00" + rgb8[y].tobytes() for y in range(h))

    def chunk(tag, body):
        c = struct.pack(">I", len(body)) + tag + body
        return c + struct.pack(">I", zlib.crc32(tag + body) & 0xFFFFFFFF)

    png = b"\x89PNG\r\n\x1a\n"
    png += chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0))
    png += chunk(b"IDAT", zlib.compress(raw, 6))
    png += chunk(b"IEND", b"")
    with open(path, "wb") as f:
        f.write(png)


def read_png(path):
    """Returns (pixels uint8 [h, w, channels], info dict)."""
    with open(path, "rb") as f:
        b = f.read()
    assert b[:8] == b"\x89PNG\r\n\x1a\n", path
    pos = 8
    idat = b""
    info = {"chunks": []}
    while pos < len(b):
        (n,) = struct.unpack(">I", b[pos:pos + 4])
        tag = b[pos + 4:pos + 8]
        body = b[pos + 8:pos + 8 + n]
        pos += 12 + n
        info["chunks"].append(tag.decode())
        if tag == b"IHDR":
            w, h, depth, ctype, _, _, interlace = struct.unpack(">IIBBBBB", body)
            info.update(w=w, h=h, depth=depth, ctype=ctype, interlace=interlace)
        elif tag == b"IDAT":
            idat += body
        elif tag == b"gAMA":
            info["gAMA"] = struct.unpack(">I", body)[0] / 100000.0
        elif tag == b"sRGB":
            info["sRGB"] = body[0]
        elif tag == b"IEND":
            break
    assert info["depth"] == 8 and info["interlace"] == 0, info
    ch = {0: 1, 2: 3, 4: 2, 6: 4}[info["ctype"]]
    w, h = info["w"], info["h"]
    raw = zlib.decompress(idat)
    stride = w * ch
    out = np.zeros((h, stride), dtype=np.int32)
    prev = np.zeros(stride, dtype=np.int32)
    p = 0
    for y in range(h):
        ft = raw[p]
        line = np.frombuffer(raw[p + 1:p + 1 + stride], dtype=np.uint8).astype(np.int32)
        p += 1 + stride
        cur = np.zeros(stride, dtype=np.int32)
        if ft == 0:
            cur = line.copy()
        elif ft == 2:
            cur = (line + prev) & 255
        else:
            for i in range(stride):
                a = cur[i - ch] if i >= ch else 0
                c = prev[i - ch] if i >= ch else 0
                bb = prev[i]
                if ft == 1:
                    pr = a
                elif ft == 3:
                    pr = (a + bb) >> 1
                else:  # paeth
                    pp = a + bb - c
                    pa, pb, pc = abs(pp - a), abs(pp - bb), abs(pp - c)
                    pr = a if (pa <= pb and pa <= pc) else (bb if pb <= pc else c)
                cur[i] = (line[i] + pr) & 255
        out[y] = cur
        prev = cur
    return out.reshape(h, w, ch).astype(np.uint8), info


# --------------------------------------------------------------------------
# Transfer functions (docs: Transfer function and opacity correction;
# Presets and degenerate ranges)
# --------------------------------------------------------------------------

class PiecewiseTF:
    """Piecewise linear in the value, held constant outside the points; two
    points at one value are a step, and at the step value the function takes
    the upper side (the later point); any value below it the lower side."""

    def __init__(self, opacity, color):
        self.ov = np.array([p[0] for p in opacity], dtype=np.float64)
        self.oy = np.array([p[1] for p in opacity], dtype=np.float64)
        self.cv = np.array([p[0] for p in color], dtype=np.float64)
        self.cy = np.array([p[1:4] for p in color], dtype=np.float64)

    @staticmethod
    def _eval(xs, ys, x):
        n = len(xs)
        ys2 = ys[:, None] if ys.ndim == 1 else ys
        i = np.searchsorted(xs, x, side="right") - 1  # the last point with xs <= x
        below = i < 0
        above = i >= n - 1
        if n >= 2:
            ii = np.clip(i, 0, n - 2)
            x0, x1 = xs[ii], xs[ii + 1]
            den = np.where(x1 > x0, x1 - x0, 1.0)
            t = np.clip((x - x0) / den, 0.0, 1.0)
            a, b = ys2[ii], ys2[ii + 1]
            out = a + (b - a) * t[:, None]
        else:
            out = np.repeat(ys2[:1], len(x), axis=0)
        out = np.where(below[:, None], ys2[0][None, :], out)
        out = np.where(above[:, None], ys2[-1][None, :], out)
        return out[:, 0] if ys.ndim == 1 else out

    def opacity(self, v):
        return self._eval(self.ov, self.oy, v)

    def color(self, v):
        return self._eval(self.cv, self.cy, v)


# docs, Presets: `LABEL_COLORS[|k| mod 10]`, the table (tab10 to 3 decimals).
LABEL_COLORS = np.array([
    [0.122, 0.467, 0.706], [1.000, 0.498, 0.055], [0.173, 0.627, 0.173], [0.839, 0.153, 0.157],
    [0.580, 0.404, 0.741], [0.549, 0.337, 0.294], [0.890, 0.467, 0.761], [0.498, 0.498, 0.498],
    [0.737, 0.741, 0.133], [0.090, 0.745, 0.812]])


class LabelsTF:
    """docs, Presets, `labels`: labels k from first = floor(min) to
    min(ceil(max), first + 255); v belongs to k for k - 0.5 <= v < k + 0.5;
    below first - 0.5 the first label, above the last's upper half the last.
    Label 0 is transparent, every other label opacity 0.2 per voxel and colour
    LABEL_COLORS[|k| mod 10]."""

    def __init__(self, vmin, vmax):
        self.first = math.floor(vmin)
        self.last = min(math.ceil(vmax), self.first + 255)

    def label(self, v):
        k = np.floor(v)
        k = np.where(v >= k + 0.5, k + 1.0, k)  # exact: k + 0.5 is representable
        return np.clip(k, self.first, self.last).astype(np.int64)

    def opacity(self, v):
        return np.where(self.label(v) == 0, 0.0, 0.2)

    def color(self, v):
        return LABEL_COLORS[np.mod(np.abs(self.label(v)), 10)]


def load_tf_toml(path):
    with open(path, "rb") as f:
        d = tomllib.load(f)
    if "transfer_function" in d:
        d = d["transfer_function"]
    return PiecewiseTF(d["opacity"], d["color"])


# docs, Presets: "Fixed points (simple, capsid for values 0..255, head for
# 0..3000)" -- the table's points as they are, whatever the data's range.
FIXED_PRESETS = {
    "simple": ([[0, 0], [40, 0], [128, 0.01], [255, 0.01]],
               [[0, 0.9, 0.6, 0.3], [128, 1.0, 0.85, 0.5], [255, 1.0, 1.0, 0.9]]),
    "capsid": ([[0, 0], [40, 0], [128, 0.03], [255, 0.03]],
               [[0, 0.3, 0.5, 1.0], [128, 0.6, 0.8, 1.0], [255, 1.0, 1.0, 1.0]]),
    "head": ([[0, 0], [350, 0], [600, 0.002], [760, 0.002], [900, 0.02], [1100, 0.02], [1500, 0],
              [2200, 0.02], [3000, 0.06]],
             [[0, 0.8, 0.4, 0.3], [600, 0.95, 0.55, 0.5], [900, 1.0, 0.85, 0.3], [1500, 0.9, 0.8, 0.7],
              [3000, 1.0, 1.0, 0.97]]),
}
# docs, Presets: "Scaled points (density, bone, soft)" -- (fraction, opacity)
# and (fraction, r, g, b).
SCALED_PRESETS = {
    "density": ([(0, 0), (0.35, 0), (0.6, 0.08), (1, 0.4)],
                [(0, 0.2, 0.3, 0.9), (0.5, 0.3, 0.9, 0.5), (1, 1.0, 0.9, 0.3)]),
    "bone": ([(0, 0), (0.12, 0), (0.2, 0.03), (0.55, 0.06), (0.7, 0.9), (1, 1.0)],
             [(0, 0.6, 0.3, 0.2), (0.25, 0.9, 0.6, 0.45), (0.7, 1.0, 0.97, 0.9), (1, 1.0, 1.0, 1.0)]),
    "soft": ([(0, 0), (0.15, 0), (0.4, 0.04), (1, 0.2)],
             [(0, 0.8, 0.5, 0.4), (1, 1.0, 0.95, 0.85)]),
}


def preset_range(vmin, vmax):
    """docs, Presets: a range narrower than max(2^-10 max(|min|, |max|), 2^-100)
    is widened downwards to that width, its top kept; computed in f64, the
    new bottom rounded to f32."""
    width = max(2.0 ** -10 * max(abs(vmin), abs(vmax)), 2.0 ** -100)
    if vmax - vmin < width:
        vmin = float(np.float32(vmax - width))
    return vmin, vmax


def scaled_point(lo, hi, f):
    """docs, Presets: at value lo + (hi - lo) f, in f32 (in f64 when hi - lo
    overflows f32). NOT IN THE DOCS: that the fraction itself is an f32 and
    the order of the f32 operations; taken as f32(lo) + f32(f32(hi - lo) * f)."""
    f32 = np.float32
    with np.errstate(over="ignore"):
        w = f32(f32(hi) - f32(lo))
    if not np.isfinite(w):
        return lo + (hi - lo) * f
    return float(f32(f32(lo) + f32(w * f32(f))))


def make_tf(spec, vol):
    # docs, Presets: "For an input file or a store it is soft, scaled to the
    # data's value range."
    spec = spec or "soft"
    if spec.endswith(".toml"):
        return load_tf_toml(spec)
    vmin, vmax = float(vol.min()), float(vol.max())
    if spec == "labels":
        return LabelsTF(vmin, vmax)
    if spec in FIXED_PRESETS:
        op, col = FIXED_PRESETS[spec]
        return PiecewiseTF(op, col)
    if spec in SCALED_PRESETS:
        lo, hi = preset_range(vmin, vmax)
        op, col = SCALED_PRESETS[spec]
        return PiecewiseTF([[scaled_point(lo, hi, f), a] for f, a in op],
                           [[scaled_point(lo, hi, f), r, g, b] for f, r, g, b in col])
    raise SystemExit(f"indep.py: unknown preset {spec!r}")


# --------------------------------------------------------------------------
# Camera (docs: Spaces and axes; View paths; Framing)
# --------------------------------------------------------------------------

AXES = {"x": np.array([1.0, 0, 0]), "y": np.array([0, 1.0, 0]), "z": np.array([0, 0, 1.0])}
POLE_COS = 1e-5


def normalize(v):
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def orbit_eye_up(axis, theta_deg, phi_deg, distance, R):
    """docs, View paths: eye = distance R e(theta, phi), target the centre, up
    the axis; at the pole (|cos phi| < 1e-5) up = -sign(sin phi) h."""
    th, ph = math.radians(theta_deg), math.radians(phi_deg)
    s, c = math.sin(th), math.cos(th)
    a, b = math.cos(ph), math.sin(ph)
    if axis == "y":
        e, h = (s * a, b, c * a), (s, 0.0, c)
    elif axis == "x":
        e, h = (b, c * a, s * a), (0.0, c, s)
    else:
        e, h = (c * a, s * a, b), (c, s, 0.0)
    up = AXES[axis].copy()
    if abs(a) < POLE_COS:
        up = -math.copysign(1.0, b) * np.array(h)
    return distance * R * np.array(e), np.zeros(3), up


def frame_basis(eye, target, up):
    """docs, Spaces and axes: right = forward x up (normalised), true up =
    right x forward."""
    fwd = normalize(target - eye)
    right = np.cross(fwd, up)
    if np.linalg.norm(right) < 1e-12:
        # docs: paravol falls back to glam's any_orthonormal_vector; that
        # algorithm is not in the docs ("give a usable up instead").
        raise SystemExit("indep.py: up parallel to the view direction (not reproducible from the docs)")
    right = normalize(right)
    return fwd, right, np.cross(right, fwd)


def keyframe_cameras(path_toml, R):
    """docs, View paths, Keyframes: eye and target in bounding radii from the
    centre (target default [0, 0, 0]), up default [0, 1, 0], frames default 10,
    jump default false. Each key but the last gives max(frames, 1) frames at
    t = i / frames, interpolated a (1 - t) + b t towards the next key; a jump
    key gives one frame, its own pose; the last key gives one frame."""
    with open(path_toml, "rb") as f:
        d = tomllib.load(f)
    keys = d.get("path", d)["keys"]

    def pose(k):
        return (np.array(k["eye"], float) * R, np.array(k.get("target", [0, 0, 0]), float) * R,
                np.array(k.get("up", [0, 1, 0]), float))

    cams = []
    for ka, kb in zip(keys[:-1], keys[1:]):
        pa, pb = pose(ka), pose(kb)
        nf = 1 if ka.get("jump", False) else max(int(ka.get("frames", 10)), 1)
        for i in range(nf):
            t = i / nf
            cams.append(tuple(a * (1 - t) + b * t for a, b in zip(pa, pb)))
    cams.append(pose(keys[-1]))
    return cams


# --------------------------------------------------------------------------
# Sampling (docs: Sampling)
# --------------------------------------------------------------------------

def central_gradient(vol):
    """docs, Sampling, Gradient / At the faces: central differences of the
    clamp-to-edge extension, taken at each corner's UNclamped index. Returned
    padded by one voxel on every side: index i + 1 holds voxel i, so index 0
    is voxel -1 (difference 0 across that face, the border voxel's own along
    it) and index dims + 1 is voxel dims."""
    v = np.pad(vol, 1, mode="edge")
    g = np.zeros(v.shape + (3,))
    for ax in range(3):
        n = v.shape[ax]
        idx = np.arange(n)
        up = np.take(v, np.minimum(idx + 1, n - 1), axis=ax)
        dn = np.take(v, np.maximum(idx - 1, 0), axis=ax)
        g[..., ax] = (up - dn) / 2.0
    return g


def quantise_normals(grad):
    """docs, Quality settings, quantised: fold onto z >= 0, octahedron
    u = x / |g|_1, v = y / |g|_1, 64^2 bins over u + v and u - v, a zero
    gradient marked zero. NOT IN THE DOCS: the bins' layout; taken as 64
    equal bins over [-1, 1] for each of u + v and u - v, the direction being
    the bin's centre (a, b) -> (u, v) = ((a + b) / 2, (a - b) / 2),
    z = max(1 - |u| - |v|, 0)."""
    g = grad.copy()
    neg = g[..., 2] < 0
    g[neg] = -g[neg]
    l1 = np.abs(g).sum(axis=-1)
    zero = l1 == 0
    nb = 64
    l1s = np.where(zero, 1.0, l1)
    u, v = g[..., 0] / l1s, g[..., 1] / l1s
    ia = np.clip(np.floor((u + v + 1) / 2 * nb), 0, nb - 1)
    ib = np.clip(np.floor((u - v + 1) / 2 * nb), 0, nb - 1)
    ac = (ia + 0.5) / nb * 2 - 1
    bc = (ib + 0.5) / nb * 2 - 1
    uc, vc = (ac + bc) / 2, (ac - bc) / 2
    zc = np.maximum(1 - np.abs(uc) - np.abs(vc), 0.0)
    out = np.stack([uc, vc, zc], axis=-1)
    out[zero] = 0
    return out


def _trilinear(a, i0, i1, f):
    """x first, then y, then z, each as a + (b - a) t (docs, Sampling)."""
    sh = (slice(None),) + (None,) * (a.ndim - 3)
    fx, fy, fz = f[:, 0][sh], f[:, 1][sh], f[:, 2][sh]
    X0, X1, Y0, Y1, Z0, Z1 = i0[:, 0], i1[:, 0], i0[:, 1], i1[:, 1], i0[:, 2], i1[:, 2]

    def lx(y, z):
        va, vb = a[X0, y, z], a[X1, y, z]
        return va + (vb - va) * fx

    def ly(z):
        va, vb = lx(Y0, z), lx(Y1, z)
        return va + (vb - va) * fy

    va, vb = ly(Z0), ly(Z1)
    return va + (vb - va) * fz


def sample(vol, grad, p, interp):
    """p: (N, 3) voxel-space positions; vol may carry trailing axes
    (preclassified records); grad is central_gradient's padded array.
    Trilinear: corner floor(p - 0.5), fractions p - 0.5 - corner, values at
    clamped indices, gradients at unclamped ones. Nearest: voxel floor(p)."""
    dims = np.array(vol.shape[:3])
    if interp == "nearest":
        c = np.floor(p).astype(np.int64)
        i = np.clip(c, 0, dims - 1)
        gi = np.clip(c + 1, 0, dims + 1)
        return vol[i[:, 0], i[:, 1], i[:, 2]], grad[gi[:, 0], gi[:, 1], gi[:, 2]]
    q = p - 0.5
    c = np.floor(q)
    f = q - c
    c = c.astype(np.int64)
    i0 = np.clip(c, 0, dims - 1)
    i1 = np.clip(c + 1, 0, dims - 1)
    g = _trilinear(grad, np.clip(c + 1, 0, dims + 1), np.clip(c + 2, 0, dims + 1), f)
    return _trilinear(vol, i0, i1, f), g


# --------------------------------------------------------------------------
# Rendering (docs: Framing; The sample lattice; Shading; Compositing)
# --------------------------------------------------------------------------

LIGHTS_CAM = [(0.0, 0.0, 1.0), (-0.6, 0.6, 0.5), (0.7, 0.2, 0.4)]
AMBIENT, DIFFUSE, SPECULAR, SHININESS = 0.25, 0.6, 0.3, 16


def corrected(a, step_voxels):
    """docs: 1 - (1 - a)^step_voxels; an opacity of exactly 0 stays 0."""
    return np.where(a > 0.0, 1.0 - (1.0 - a) ** step_voxels, 0.0)


def shade(base, gw, L, Hh, flat):
    nrm = gw / np.sqrt(np.where(flat, 1.0, (gw * gw).sum(axis=1)))[:, None]
    ndl = np.abs(nrm @ L.T).sum(axis=1)
    spec = (np.abs(nrm @ Hh.T) ** SHININESS).sum(axis=1)
    col = base * (AMBIENT + DIFFUSE * ndl)[:, None] + SPECULAR * spec[:, None]
    return np.where(flat[:, None], base * AMBIENT, col)


def render_frame(vol, spacing, grad, tf, eye, target, up, opts):
    W, H = opts["width"], opts["height"]
    dims = np.array(vol.shape, dtype=np.float64)
    ext = dims * spacing
    R = np.linalg.norm(ext) / 2.0  # bounding radius
    r = R if opts["framing"] == "sphere" else ext.max() / 2.0  # fit radius
    fwd, right, tup = frame_basis(eye, target, up)
    px, py = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)  # pixel centres, row 0 on top
    px, py = px.ravel(), py.ravel()
    zoom = opts["zoom"]
    if opts["projection"] == "ortho":
        pix = (2.0 * r * 1.02 / zoom) / H  # view height / rows (square pixels)
        u = (px - W / 2.0) * pix
        v = (H / 2.0 - py) * pix
        base = target - fwd * R  # the image plane one bounding radius behind the target
        org = base[None, :] + u[:, None] * right[None, :] + v[:, None] * tup[None, :]
        dirs = np.repeat(fwd[None, :], len(u), axis=0)
    else:
        d = np.linalg.norm(eye - target)
        fov = 90.0 / zoom if d <= r else math.degrees(2.0 * math.asin(r / d)) * 1.08 / zoom
        fov = min(max(fov, 0.01), 170.0)
        th = math.tan(math.radians(fov) / 2.0)
        u = (2.0 * px / W - 1.0) * th * (W / H)
        v = (1.0 - 2.0 * py / H) * th
        dirs = normalize(fwd[None, :] + u[:, None] * right[None, :] + v[:, None] * tup[None, :])
        org = np.repeat(eye[None, :], len(u), axis=0)
    dt = opts["step"] * spacing.min()

    # The ray's interval inside the closed box (world [-e/2, e/2], which is
    # voxel space [0, dims]); samples k in ceil(t0/dt) ..= floor(t1/dt).
    lo, hi = -ext / 2.0, ext / 2.0
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / dirs
        ta = (lo[None, :] - org) * inv
        tb = (hi[None, :] - org) * inv
    tmin, tmax = np.minimum(ta, tb), np.maximum(ta, tb)
    zero = dirs == 0.0
    inside = (org >= lo[None, :]) & (org <= hi[None, :])
    tmin = np.where(zero, np.where(inside, -np.inf, np.inf), tmin)
    tmax = np.where(zero, np.where(inside, np.inf, -np.inf), tmax)
    t0 = np.maximum(tmin.max(axis=1), 0.0)
    t1 = tmax.min(axis=1)
    hit = t1 >= t0
    k0 = np.where(hit, np.ceil(t0 / dt), 0).astype(np.int64)
    k1 = np.where(hit, np.floor(t1 / dt), -1).astype(np.int64)

    n = W * H
    rgb = np.zeros((n, 3))
    alpha = np.zeros(n)
    alive = k1 >= k0
    et = opts["early_termination"]
    # Lights follow the frame; the viewer is -forward for every ray.
    L = np.array([normalize(right * lx + tup * ly - fwd * lz) for lx, ly, lz in LIGHTS_CAM])
    Hh = normalize(L - fwd[None, :])
    sv = opts["step"]
    idims = dims.astype(np.int64)
    nsteps = int((k1 - k0).max()) + 1 if alive.any() else 0
    for j in range(nsteps):
        k = k0 + j
        act = alive & (k <= k1)
        if not act.any():
            break
        idx = np.nonzero(act)[0]
        pw = org[idx] + dirs[idx] * (k[idx] * dt)[:, None]  # never accumulated
        pv = pw / spacing[None, :] + dims[None, :] / 2.0
        if opts.get("records") is not None:
            rec, g = sample(opts["records"], grad, pv, opts["interp"])
            base, a = rec[:, :3], rec[:, 3]
        else:
            val, g = sample(vol, grad, pv, opts["interp"])
            a = corrected(tf.opacity(val), sv)
            base = tf.color(val)
        keep = a != 0.0  # samples of corrected opacity 0 are skipped
        idx, a, base, g, pv = idx[keep], a[keep], base[keep], g[keep], pv[keep]
        if opts["shading"] and opts.get("qnormals") is not None:
            # quantised: the direction of the nearest voxel (of the corner's
            # eight, offset 1 on each axis whose fraction is >= 0.5).
            if opts["interp"] == "nearest":
                c = np.floor(pv).astype(np.int64)
            else:
                q = pv - 0.5
                c = np.floor(q)
                c = (c + (q - c >= 0.5)).astype(np.int64)
            # NOT IN THE DOCS: a nearest corner outside the volume; taken, as
            # in exact, at its unclamped index of the padded differences.
            c = np.clip(c + 1, 0, idims + 1)
            gw = opts["qnormals"][c[:, 0], c[:, 1], c[:, 2]] / spacing[None, :]
            col = shade(base, gw, L, Hh, (gw * gw).sum(axis=1) == 0.0)
        elif opts["shading"]:
            gw = g / spacing[None, :]
            col = shade(base, gw, L, Hh, (gw * gw).sum(axis=1) < 1e-12)
        else:
            col = base
        w = (1.0 - alpha[idx]) * a
        rgb[idx] += col * w[:, None]
        alpha[idx] += w
        if et < 1.0:
            alive[idx[alpha[idx] >= et]] = False
    # Background: always black, so the pixel is the accumulated rgb.
    return rgb.reshape(H, W, 3), alpha.reshape(H, W)


def to8(img):
    """docs, Output images: round(clamp(c, 0, 1) * 255), half away from zero."""
    x = np.clip(img, 0.0, 1.0) * 255.0
    f = np.floor(x)
    return (f + (x - f >= 0.5)).astype(np.uint8)


def main(argv=None, tie_shift=0.0):
    """tie_shift is not a rendering rule: compare.py uses it (world units,
    moving every eye and target along its forward vector, so the sample
    lattice slides by that much) to decide the documented f32 ties both ways
    (docs, Ties in f32)."""
    ap = argparse.ArgumentParser()
    ap.add_argument("--input", required=True)
    ap.add_argument("--tf", default=None)
    ap.add_argument("--image", default="256x256")
    ap.add_argument("--frames", type=int, default=120)
    ap.add_argument("--orbit-step", type=float, default=1.0)
    ap.add_argument("--orbit-start", type=float, default=0.0)
    ap.add_argument("--axis", default="y")
    ap.add_argument("--elevation", type=float, default=0.0)
    ap.add_argument("--projection", default="ortho")
    ap.add_argument("--zoom", type=float, default=1.0)
    ap.add_argument("--framing", default="sphere")
    ap.add_argument("--interp", default="trilinear")
    ap.add_argument("--step", type=float, default=1.0)
    ap.add_argument("--shading", default="on")
    ap.add_argument("--early-termination", type=float, default=0.99)
    ap.add_argument("--path", default=None)
    ap.add_argument("--quality", default="exact")
    ap.add_argument("--out", required=True)
    a = ap.parse_args(argv)
    vol, spacing = read_nrrd(a.input)
    tf = make_tf(a.tf, vol)
    W, H = (int(x) for x in a.image.lower().split("x"))
    proj = "ortho" if a.projection.startswith("ortho") else "perspective"
    opts = dict(width=W, height=H, framing=a.framing, zoom=a.zoom, projection=proj,
                step=a.step, interp=a.interp, shading=a.shading in ("on", "true", "1"),
                early_termination=a.early_termination)
    grad = central_gradient(vol)
    if a.quality in ("preclassified", "quantised"):
        # Each voxel's record: (r, g, b, corrected a) at its value.
        flat = vol.ravel()
        al = corrected(tf.opacity(flat), opts["step"])
        opts["records"] = np.concatenate([tf.color(flat), al[:, None]], axis=1).reshape(vol.shape + (4,))
    if a.quality == "quantised":
        opts["qnormals"] = quantise_normals(grad)
    R = np.linalg.norm(np.array(vol.shape) * spacing) / 2.0
    path = None
    if a.path:
        with open(a.path, "rb") as f:
            path = tomllib.load(f)
        path = path.get("path", path)
    if path is not None and path.get("kind", "orbit") == "keyframes":
        cams = keyframe_cameras(a.path, R)
    elif path is not None:
        cams = [orbit_eye_up(path.get("axis", "y"),
                             path.get("start_deg", 0.0) + path.get("step_deg", 1.0) * f,
                             path.get("elevation_deg", 0.0), path.get("distance", 2.5), R)
                for f in range(path.get("frames", 120))]
    else:
        cams = [orbit_eye_up(a.axis, a.orbit_start + a.orbit_step * f, a.elevation, 2.5, R)
                for f in range(a.frames)]
    if tie_shift:
        cams = [(e + tie_shift * normalize(t - e), t + tie_shift * normalize(t - e), u) for e, t, u in cams]
    os.makedirs(a.out, exist_ok=True)
    for f, (eye, tgt, up) in enumerate(cams):
        img, _ = render_frame(vol, spacing, grad, tf, eye, tgt, up, opts)
        np.save(os.path.join(a.out, f"frame_{f:04}.npy"), img)
        write_png(os.path.join(a.out, f"frame_{f:04}.png"), to8(img))


if __name__ == "__main__":
    main()
