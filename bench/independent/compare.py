#!/usr/bin/env python3
"""Build small test cases, render each with paravol and with indep.py (an f64
renderer written from docs/conventions.md), and print PSNR / max difference
per frame. Exits 1 when any case fails (or errors), 0 when all pass.

    python3 bench/independent/compare.py [--quick] [--only SUBSTR]...
                                         [--root DIR] [--keep] [--json FILE]

--quick runs the quick subset (cases marked quick=True; about 4 s on 2 cores); the full
run is the default. PARAVOL (environment) names the binary, default
<repo>/target/release/paravol. --root is the scratch directory (default a
new one under $TMPDIR, removed at the end unless --keep).

Pass thresholds, per frame, over 8-bit RGB:
  * every case: PSNR >= 45 dB (docs/accuracy.md's figure for an f64 renderer
    against the fast path on smooth scenes; both renderers use the same
    sample lattice, so what is left is paravol's f32 arithmetic and its
    4096-knot lookup table, which stay far above that);
  * exact cases (label maps with steps, the labels preset, constant volumes):
    also no channel more than 1 level apart (one 8-bit rounding flip);
  * documented f32 ties (docs "Ties in f32": samples exactly on a face or a
    voxel boundary, which f32 and f64 may decide differently): the lower,
    stated threshold in TIES, for the few cases listed there only.
A case also fails when paravol's frame names or PNG encoding differ from
docs "Output images" (frame_NNNN.png, 8-bit RGB colour type 2, no gAMA, sRGB
or iCCP chunk).
"""
import argparse
import json
import math
import os
import shutil
import subprocess
import sys
import tempfile
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
import indep  # noqa: E402
import formats  # noqa: E402

PARAVOL = os.environ.get("PARAVOL") or os.path.normpath(os.path.join(HERE, "..", "..", "target", "release",
                                                                      "paravol"))
PSNR_MIN = 45.0
EXACT_MAXD = 1

# Documented f32 ties (docs "Ties in f32"), case name -> (PSNR floor in dB,
# why). Kept tiny: a case goes here only when its differences were traced
# to rays whose samples land exactly on a face or a voxel boundary. Such a
# case passes when its PSNR is at least the floor AND every pixel is within
# 1 level of one of three f64 renderings: as is, and with the sample lattice
# slid by -TIE_SHIFT and +TIE_SHIFT along the view (the ties decided one way
# and the other). Each has a twin off the ties ("step 0.999") held to the
# ordinary thresholds.
TIE_SHIFT = 1e-4
TIES = {
    # 16x24x48 seen along -x (theta 90, extent framing): R = 28 and e_x/2 = 8,
    # so every ray's samples sit at integer voxel-space x, the first on the
    # far face and the last on the near one (the docs' own example: "an
    # orthographic view along an axis with R - e/2 a multiple of dt"). sin and
    # cos of 90 degrees are inexact in f32, so paravol takes the face samples
    # on some rays and not on others (and, with nearest, reads voxel j or
    # j - 1 at p = j). The f64 renderings with the ties decided either way
    # differ from each other by 33.9 dB (nearest) and 35.4 dB (trilinear);
    # the floor is below that: any mix of tie decisions is allowed, other
    # differences are caught by the per-pixel bracket.
    "faces, theta 90 axis y, extent": (30.0, "every sample on a face or a voxel boundary"),
    "faces, nearest, theta 90 axis y, extent": (30.0, "every sample on a face or a voxel boundary"),
}


# A smooth, asymmetric transfer function: a ramp with a bend inside the range,
# colours varying with the value so that the orientation shows.
SMOOTH_TF = """opacity = [[0, 0.0], [30, 0.0], [120, 0.1], [200, 0.3], [255, 0.6]]
color = [[0, 0.2, 0.4, 1.0], [100, 0.9, 0.5, 0.2], [180, 1.0, 1.0, 0.6], [255, 1.0, 0.2, 0.2]]
"""
# Label map transfer function: steps at 1, 2 and 3 (two points at one value).
LABEL_TF = """opacity = [[0, 0.0], [1, 0.0], [1, 0.15], [2, 0.15], [2, 0.4], [3, 0.4], [3, 0.9]]
color = [[0, 0, 0, 0], [1, 0, 0, 0], [1, 1.0, 0.1, 0.1], [2, 1.0, 0.1, 0.1], [2, 0.1, 0.9, 0.2], [3, 0.1, 0.9, 0.2], [3, 0.2, 0.3, 1.0]]
"""
# Same, for a u16 / f32 volume with values in the thousands.
WIDE_TF = """opacity = [[0, 0.0], [500, 0.0], [2000, 0.05], [4000, 0.25]]
color = [[0, 0.2, 0.4, 1.0], [2000, 0.9, 0.6, 0.3], [4000, 1.0, 1.0, 1.0]]
"""
KEYFRAMES = """kind = "keyframes"
[[keys]]
eye = [0.0, 0.0, 2.5]
frames = 2
[[keys]]
eye = [2.5, 0.0, 0.0]
frames = 1
jump = true
[[keys]]
eye = [0.0, 2.5, 0.1]
"""



def noise(dims, seed=1, amp=255):
    """Smoothed random values filling the whole box, up to its faces."""
    rng = np.random.default_rng(seed)
    v = rng.random(dims)
    for ax in range(3):
        v = (np.roll(v, 1, ax) + 2 * v + np.roll(v, -1, ax)) / 4
    v = (v - v.min()) / (v.max() - v.min())
    return np.round(v * amp)


def blob(dims, spacing=(1, 1, 1), amp=255):
    """Three Gaussians off centre with different heights and widths (x fastest)."""
    nx, ny, nz = dims
    x = (np.arange(nx) + 0.5) / nx
    y = (np.arange(ny) + 0.5) / ny
    z = (np.arange(nz) + 0.5) / nz
    X, Y, Z = np.meshgrid(x, y, z, indexing="ij")
    v = (1.0 * np.exp(-((X - 0.4) ** 2 + (Y - 0.45) ** 2 + (Z - 0.5) ** 2) / (2 * 0.18 ** 2))
         + 0.7 * np.exp(-((X - 0.72) ** 2 + (Y - 0.7) ** 2 + (Z - 0.35) ** 2) / (2 * 0.09 ** 2))
         + 0.5 * np.exp(-((X - 0.3) ** 2 + (Y - 0.2) ** 2 + (Z - 0.75) ** 2) / (2 * 0.07 ** 2)))
    return np.clip(v / v.max() * amp, 0, amp)


def labels(dims, offset=0):
    nx, ny, nz = dims
    X, Y, Z = np.meshgrid(np.arange(nx), np.arange(ny), np.arange(nz), indexing="ij")
    v = np.zeros(dims)
    c = np.array(dims) / 2.0
    r = np.sqrt(((X + 0.5 - c[0])) ** 2 + ((Y + 0.5 - c[1])) ** 2 + ((Z + 0.5 - c[2])) ** 2)
    v[r < 0.45 * min(dims)] = 1
    v[(X > nx * 0.55) & (r < 0.45 * min(dims))] = 2
    v[(Y < ny * 0.35) & (Z > nz * 0.5) & (r < 0.4 * min(dims))] = 3
    v[(X < 6) & (Y < 6) & (Z < 6)] = 2  # a cube in a corner (x-, y-, z-)
    return v + offset


def psnr(a, b):
    d = a.astype(np.float64) - b.astype(np.float64)
    mse = float((d ** 2).mean())
    return math.inf if mse == 0 else 10 * math.log10(255.0 ** 2 / mse)




class Case:
    def __init__(self, name, vol, spacing=(1, 1, 1), tf="smooth.toml", args=(), exact=False,
                 nrrd_type="uint8", dtype=np.uint8, path=None, quick=False, fmt=None, ref_vol=None):
        self.name, self.vol, self.spacing, self.tf, self.args = name, vol, spacing, tf, list(args)
        self.exact, self.nrrd_type, self.dtype, self.path, self.quick = exact, nrrd_type, dtype, path, quick
        # fmt(dir) writes paravol's input in another format and returns its
        # path; indep.py reads vol.nrrd (ref_vol if given, else vol).
        self.fmt, self.ref_vol = fmt, ref_vol


def cases():
    b32 = blob((32, 32, 32))
    nc = blob((40, 24, 32))
    an = (1.0, 1.5, 0.8)
    img = ["--image", "64x64"]
    view = ["--orbit-start", "30", "--elevation", "20"]
    cs = []
    for axis in ("y", "x", "z"):
        for el in (0, 20):
            cs.append(Case(f"blob32 axis {axis} el {el} start 30", b32, quick=(axis, el) == ("y", 20),
                           args=img + ["--axis", axis, "--elevation", str(el), "--orbit-start", "30"]))
    cs.append(Case("noncubic 40x24x32 aniso sphere", nc, spacing=an, quick=True,
                   args=["--image", "80x56", "--orbit-start", "25", "--elevation", "15"]))
    cs.append(Case("noncubic aniso extent", nc, spacing=an,
                   args=["--image", "80x56", "--orbit-start", "25", "--elevation", "15", "--framing", "extent"]))
    cs.append(Case("noncubic aniso extent zoom 1.3 axis x", nc, spacing=an,
                   args=["--image", "56x72", "--axis", "x", "--orbit-start", "60", "--framing", "extent",
                         "--zoom", "1.3"]))
    cs.append(Case("perspective blob32 el 20", b32, quick=True,
                   args=img + ["--projection", "perspective"] + view))
    cs.append(Case("perspective noncubic aniso zoom 2", nc, spacing=an,
                   args=["--image", "80x56", "--projection", "perspective", "--orbit-start", "70",
                         "--zoom", "2"]))
    cs.append(Case("nearest", b32, args=img + ["--interp", "nearest"] + view))
    cs.append(Case("shading off", b32, args=img + ["--shading", "off"] + view))
    cs.append(Case("nearest + shading off", b32,
                   args=img + ["--interp", "nearest", "--shading", "off", "--orbit-start", "30"]))
    cs.append(Case("step 0.5", b32, args=img + ["--step", "0.5"] + view))
    cs.append(Case("step 2", b32, args=img + ["--step", "2"] + view))
    cs.append(Case("early termination off", b32, tf="dense.toml",
                   args=img + ["--early-termination", "1.0", "--orbit-start", "30"]))
    cs.append(Case("early termination 0.99 (dense)", b32, tf="dense.toml", args=img + ["--orbit-start", "30"]))
    lab = labels((32, 32, 32))
    cs.append(Case("labels TOML steps 1/2/3", lab, tf="labels.toml", exact=True, quick=True, args=img + view))
    cs.append(Case("labels TOML steps, shading off, nearest", lab, tf="labels.toml", exact=True,
                   args=img + ["--orbit-start", "30", "--shading", "off", "--interp", "nearest"]))
    cs.append(Case("labels preset, labels 0..3", lab, tf="labels", exact=True, args=img + view))
    cs.append(Case("labels preset, labels 1..4 (no 0)", labels((32, 32, 32), offset=1), tf="labels",
                   exact=True, args=img + view))
    cs.append(Case("labels preset, negative labels -2..1 (i16)", labels((32, 32, 32)) - 2, tf="labels",
                   exact=True, quick=True, nrrd_type="short", dtype=np.int16, args=img + view))
    labw = labels((32, 32, 32)) * 4 - 13  # -13, -9, -5, -1: |k| mod 10 = 3, 9, 5, 1
    cs.append(Case("labels preset, labels -13..-1 (i16)", labw, tf="labels", exact=True,
                   nrrd_type="short", dtype=np.int16, args=img + view))
    many = np.floor(noise((30, 30, 30), seed=7, amp=299))
    cs.append(Case("labels preset, 300 labels (u16)", many, tf="labels", nrrd_type="uint16",
                   dtype=np.uint16, args=img + ["--orbit-start", "30", "--shading", "off"]))
    for c in (180, 77):
        cs.append(Case(f"constant {c}, --tf soft", np.full((24, 24, 24), float(c)), tf="soft", exact=True,
                       quick=c == 77, args=["--image", "48x48", "--elevation", "20"]))
        cs.append(Case(f"constant {c}, default TF (soft)", np.full((24, 24, 24), float(c)), tf=None, exact=True,
                       args=["--image", "48x48", "--elevation", "20"]))
    cs.append(Case("constant 0 (u8), default TF (soft)", np.zeros((24, 24, 24)), tf=None, exact=True,
                   args=["--image", "48x48", "--elevation", "20"]))
    cs.append(Case("constant -50 (f32), --tf bone", np.full((24, 24, 24), -50.0), tf="bone", exact=True,
                   nrrd_type="float", dtype=np.float32, args=["--image", "48x48", "--elevation", "20"]))
    cs.append(Case("constant 1e-30 (f32), --tf density", np.full((24, 24, 24), 1e-30), tf="density", exact=True,
                   nrrd_type="float", dtype=np.float32, args=["--image", "48x48", "--elevation", "20"]))
    tiny = np.full((24, 24, 24), 100.0)
    tiny[12:, :, :] = 101.0
    cs.append(Case("tiny range 100/101, --tf soft", tiny, tf="soft",
                   args=["--image", "48x48", "--elevation", "20", "--orbit-start", "30"]))
    cs.append(Case("tiny range 100/101, default TF (soft)", tiny, tf=None,
                   args=["--image", "48x48", "--elevation", "20", "--orbit-start", "30"]))
    for el in ("90", "-90", "89.9"):
        cs.append(Case(f"pole el {el}, 3 frames step 30", b32, quick=el == "90",
                       args=img + ["--elevation", el, "--frames", "3", "--orbit-step", "30"]))
    cs.append(Case("pole el 90 axis z, 3 frames", nc, spacing=an,
                   args=["--image", "64x64", "--axis", "z", "--elevation", "90", "--frames", "3",
                         "--orbit-step", "40", "--orbit-start", "10"]))
    b16 = blob((32, 28, 24), amp=4000)
    cs.append(Case("u16 volume", b16, tf="wide.toml", nrrd_type="uint16", dtype=np.uint16, args=img + view))
    cs.append(Case("f32 volume", b16 * 1.0001 + 0.25, tf="wide.toml", nrrd_type="float", dtype=np.float32,
                   args=img + view))
    cs.append(Case("i16 volume (negative values)", b16 - 1000, tf="wide.toml", nrrd_type="short",
                   dtype=np.int16, args=img + view))
    cs.append(Case("keyframes (README example)", b32, path="keys.toml", quick=True, args=img))
    cs.append(Case("keyframes perspective, eye inside sphere, target+up", b32, path="keys2.toml",
                   args=img + ["--projection", "perspective"]))
    cs.append(Case("orbit --path, distance 0.9, perspective", b32, path="orbit.toml",
                   args=img + ["--projection", "perspective"]))
    nz = noise((28, 36, 32))
    cs.append(Case("noise to the faces, aniso, el 33", nz, spacing=(0.9, 1.1, 1.3), tf="noise.toml", quick=True,
                   args=["--image", "63x47", "--orbit-start=-17", "--elevation", "33"]))
    cs.append(Case("noise, perspective, axis x, step 0.5", nz, spacing=(0.9, 1.1, 1.3), tf="noise.toml",
                   args=["--image", "63x47", "--axis", "x", "--orbit-start", "200", "--elevation=-40",
                         "--projection", "perspective", "--step", "0.5"]))
    nzt = noise((28, 36, 32), seed=5)
    cs.append(Case("noise, nearest, ET 0.5", nzt, tf="noise.toml",
                   args=["--image", "60x60", "--interp", "nearest", "--early-termination", "0.5",
                         "--orbit-start", "45", "--elevation", "10"]))
    face = noise((16, 24, 48), seed=3)
    cs.append(Case("samples exactly on the faces (16x24x48, theta 0)", face, tf="noise.toml",
                   args=["--image", "64x64"]))
    cs.append(Case("faces, perspective theta 0", face, tf="noise.toml",
                   args=["--image", "64x64", "--projection", "perspective"]))
    cs.append(Case("faces, theta 90 axis y, extent", face, tf="noise.toml", quick=True,
                   args=["--image", "64x64", "--orbit-start", "90", "--framing", "extent"]))
    cs.append(Case("faces, nearest, theta 90 axis y, extent", face, tf="noise.toml",
                   args=["--image", "64x64", "--orbit-start", "90", "--framing", "extent", "--interp", "nearest"]))
    for interp in ("trilinear", "nearest"):  # the two TIES cases' twins off the ties
        cs.append(Case(f"faces, {interp}, theta 90, extent, step 0.999 (no ties)", face, tf="noise.toml",
                       args=["--image", "64x64", "--orbit-start", "90", "--framing", "extent", "--interp", interp,
                             "--step", "0.999"]))
    cs.append(Case("step TF at the lowest value (100 -> 0.5)", b32, tf="lowstep.toml", args=img + view))
    fl = blob((32, 32, 32), amp=1.0)
    cs.append(Case("f32 0..1, steps at 0.5 (on a knot) and 0.3 (not)", fl, tf="frac.toml",
                   nrrd_type="float", dtype=np.float32, args=img + ["--orbit-start", "30"]))
    for q in ("preclassified", "quantised"):
        cs.append(Case(f"quality {q}", b32, quick=q == "quantised", args=img + ["--quality", q] + view))
        cs.append(Case(f"quality {q}, labels TOML", lab, tf="labels.toml", args=img + ["--quality", q] + view))
        cs.append(Case(f"quality {q}, noise to the faces", nz, spacing=(0.9, 1.1, 1.3), tf="noise.toml",
                       args=["--image", "63x47", "--orbit-start=-17", "--elevation", "33", "--quality", q]))
    for p in ("bone", "density", "soft", "simple", "capsid"):
        cs.append(Case(f"preset {p} on blob", b32, tf=p, args=img + view))
    cs.append(Case("preset head on u16 blob 0..3000", b16 * 0.75, tf="head", nrrd_type="uint16", dtype=np.uint16,
                   args=img + view))
    cs.append(Case("preset capsid (fixed 0..255) on u16 blob 0..4000", b16, tf="capsid", nrrd_type="uint16", quick=True,
                   dtype=np.uint16, args=img + view))
    cs.append(Case("preset bone (scaled) on i16 blob -1000..3000", b16 - 1000, tf="bone", nrrd_type="short",
                   dtype=np.int16, args=img + view))
    cs.append(Case("blob, default TF (soft)", b32, tf=None, args=img))
    for t, what in (("single", "one point (constant everywhere)"), ("narrow", "points inside the data range only"),
                    ("triple", "three points at one value")):
        cs.append(Case(f"TF {t}: {what}", b32, tf=t + ".toml", args=img + view))
    cs.append(Case("step 0.7, aniso", nc, spacing=an, args=["--image", "80x56", "--step", "0.7", "--orbit-start", "25"]))
    cs.append(Case("elevation 120 (beyond the pole)", b32, args=img + ["--elevation", "120", "--orbit-start", "30"]))
    cs.append(Case("elevation -135, axis x", nc, spacing=an,
                   args=img + ["--elevation=-135", "--axis", "x", "--orbit-start", "30"]))
    cs.append(Case("pole el 90 axis x, 3 frames", nc, spacing=an,
                   args=img + ["--axis", "x", "--elevation", "90", "--frames", "3", "--orbit-step", "50"]))
    cs.append(Case("pole el -90 axis z, 2 frames", nc, spacing=an,
                   args=img + ["--axis", "z", "--elevation=-90", "--frames", "2", "--orbit-step=-70",
                               "--orbit-start", "15"]))
    cs.append(Case("perspective zoom 0.1 (fov clamp 170)", b32, args=img + ["--projection", "perspective",
                                                                          "--zoom", "0.1"]))
    cs.append(Case("perspective zoom 30", b32, args=img + ["--projection", "perspective", "--zoom", "30"]))
    cs.append(Case("ortho zoom 0.3, wide image 96x40", nc, spacing=an, args=["--image", "96x40", "--zoom", "0.3",
                                                                           "--orbit-start", "10"]))
    cs.append(Case("odd image 7x5, zoom 4", b32, args=["--image", "7x5", "--zoom", "4"]))
    cs.append(Case("keyframes with a jump in the middle", b32, path="keys3.toml", args=img))
    cs.append(Case("keyframes, a middle key without frames (10)", b32, path="keys4.toml", args=["--image", "48x48"]))
    fa = ["--image", "80x56", "--orbit-start", "25", "--elevation", "15"]
    F = formats
    fmts = [
        ("NIfTI .nii", lambda d: (F.write_nifti(d + "/v.nii", nc, an), d + "/v.nii")[1]),
        ("NIfTI .nii.gz", lambda d: (F.write_nifti(d + "/v.nii.gz", nc, an), d + "/v.nii.gz")[1]),
        ("NIfTI negative pixdim[1]", lambda d: (F.write_nifti(d + "/v.nii", nc, an, pixdim_sign=-1), d + "/v.nii")[1]),
        ("NIfTI sform_code 1", lambda d: (F.write_nifti(d + "/v.nii", nc, an, sform=1), d + "/v.nii")[1]),
        ("MRC mode 2, mapc/r/s 1 2 3", lambda d: (F.write_mrc(d + "/v.mrc", nc, an), d + "/v.mrc")[1]),
        ("MRC mode 2, mapc/r/s 3 2 1", lambda d: (F.write_mrc(d + "/v.mrc", nc, an, axis_order=(3, 2, 1)),
                                                  d + "/v.mrc")[1]),
        ("MRC mode 2, mapc/r/s 2 3 1", lambda d: (F.write_mrc(d + "/v.mrc", nc, an, axis_order=(2, 3, 1)),
                                                  d + "/v.mrc")[1]),
        ("NRRD gzip", lambda d: (F.write_nrrd_variant(d + "/g.nrrd", nc, an, encoding="gzip"), d + "/g.nrrd")[1]),
        ("NRRD space directions", lambda d: (F.write_nrrd_variant(d + "/s.nrrd", nc, an, directions=True),
                                             d + "/s.nrrd")[1]),
        ("NRRD detached .nhdr", lambda d: (F.write_nrrd_variant(d + "/v.nhdr", nc, an, detached=True),
                                           d + "/v.nhdr")[1]),
        ("raw + JSON sidecar (u8, .raw named)", lambda d: (F.write_raw_json(d + "/v.raw", nc, an, "u8", np.uint8),
                                                           d + "/v.raw")[1]),
    ]
    for name, fn in fmts:
        cs.append(Case(f"format: {name}", nc, spacing=an, args=fa, fmt=fn,
                       ref_vol=nc.astype(np.float32).astype(np.float64) if "MRC" in name else None))
    cs.append(Case("format: NIfTI scl_slope 2 inter 10", nc, spacing=an, args=fa, tf="scl.toml",
                   ref_vol=nc.astype(np.uint8) * 2.0 + 10.0,
                   fmt=lambda d: (F.write_nifti(d + "/v.nii", nc, an, slope=2.0, inter=10.0), d + "/v.nii")[1]))
    cs.append(Case("format: NRRD big-endian u16", nc * 10, spacing=an, args=fa, tf="wide.toml",
                   nrrd_type="uint16", dtype=np.uint16,
                   fmt=lambda d: (F.write_nrrd_variant(d + "/b.nrrd", nc * 10, an, "uint16", np.uint16,
                                                       endian="big"), d + "/b.nrrd")[1]))
    cs.append(Case("format: raw + JSON i16 big-endian (.json named)", nc * 10 - 700, spacing=an, args=fa, quick=True,
                   tf="wide.toml", ref_vol=(nc * 10 - 700).astype(np.int16).astype(np.float64),
                   fmt=lambda d: (F.write_raw_json(d + "/w.raw", nc * 10 - 700, an, "i16", np.int16,
                                                   endian="big"), d + "/w.json")[1]))
    return cs

NOISE_TF = """opacity = [[0, 0.0], [60, 0.0], [140, 0.15], [255, 0.5]]
color = [[0, 0.1, 0.3, 0.8], [128, 0.8, 0.5, 0.3], [255, 0.9, 0.9, 0.6]]
"""
LOWSTEP_TF = """opacity = [[100, 0.0], [100, 0.3], [255, 0.5]]
color = [[100, 0.3, 0.6, 0.9], [255, 0.9, 0.7, 0.4]]
"""
FRAC_TF = """opacity = [[0, 0.0], [0.3, 0.0], [0.3, 0.1], [0.5, 0.1], [0.5, 0.4], [1, 0.4]]
color = [[0, 0.5, 0.5, 0.5], [0.3, 0.5, 0.5, 0.5], [0.3, 0.9, 0.3, 0.2], [0.5, 0.9, 0.3, 0.2], [0.5, 0.2, 0.5, 0.9], [1, 0.2, 0.5, 0.9]]
"""
KEYS2 = """kind = "keyframes"
[[keys]]
eye = [0.3, 0.2, 0.8]
target = [0.1, 0.0, -0.2]
up = [0.0, 1.0, 0.3]
frames = 2
[[keys]]
eye = [0.9, -0.4, 0.3]
target = [0.0, 0.1, 0.0]
up = [0.2, 1.0, 0.0]
"""
KEYS3 = """kind = "keyframes"
[[keys]]
eye = [0.0, 0.0, 2.5]
frames = 3
[[keys]]
eye = [2.5, 0.0, 0.0]
frames = 2
jump = true
[[keys]]
eye = [0.0, 1.5, 2.0]
frames = 2
[[keys]]
eye = [-2.5, 0.0, 0.0]
"""
KEYS4 = """kind = "keyframes"
[[keys]]
eye = [0.0, 0.0, 2.5]
frames = 1
[[keys]]
eye = [2.5, 0.5, 0.0]
[[keys]]
eye = [0.0, 0.0, -2.5]
"""
ORBIT = """kind = "orbit"
axis = "y"
start_deg = 20.0
step_deg = 15.0
frames = 2
distance = 0.9
elevation_deg = 10.0
"""
SCL_TF = """opacity = [[10, 0.0], [70, 0.0], [250, 0.1], [410, 0.3], [520, 0.6]]
color = [[10, 0.2, 0.4, 1.0], [210, 0.9, 0.5, 0.2], [370, 1.0, 1.0, 0.6], [520, 1.0, 0.2, 0.2]]
"""
DENSE_TF = """opacity = [[0, 0.0], [20, 0.0], [80, 0.5], [255, 0.9]]
color = [[0, 1.0, 0.8, 0.6], [255, 0.3, 0.5, 1.0]]
"""




TOMLS = {"smooth.toml": SMOOTH_TF, "labels.toml": LABEL_TF, "wide.toml": WIDE_TF, "dense.toml": DENSE_TF,
         "keys.toml": KEYFRAMES, "keys2.toml": KEYS2, "keys3.toml": KEYS3, "keys4.toml": KEYS4,
         "orbit.toml": ORBIT, "noise.toml": NOISE_TF, "lowstep.toml": LOWSTEP_TF, "frac.toml": FRAC_TF,
         "scl.toml": SCL_TF,
         "single.toml": "opacity = [[0, 0.05]]\ncolor = [[0, 0.5, 0.7, 0.9]]\n",
         "narrow.toml": "opacity = [[80, 0.02], [160, 0.3]]\ncolor = [[100, 0.9, 0.2, 0.2], [140, 0.2, 0.9, 0.2]]\n",
         "triple.toml": "opacity = [[0, 0.0], [100, 0.05], [100, 0.02], [100, 0.3], [255, 0.6]]\n"
                        "color = [[0, 0.5, 0.5, 0.2], [120, 0.2, 0.2, 0.9], [120, 0.9, 0.9, 0.2], "
                        "[255, 1.0, 1.0, 0.0]]\n"}
BAD_CHUNKS = ("gAMA", "sRGB", "iCCP")


def run_case(c, root, log):
    d = os.path.join(root, "".join(ch if ch.isalnum() else "_" for ch in c.name))
    shutil.rmtree(d, ignore_errors=True)
    os.makedirs(d)
    vol_path = os.path.join(d, "vol.nrrd")
    if c.ref_vol is not None:
        indep.write_nrrd(vol_path, c.ref_vol, c.spacing, "double", np.float64)
    else:
        indep.write_nrrd(vol_path, c.vol, c.spacing, c.nrrd_type, c.dtype)
    in_path = c.fmt(d) if c.fmt else vol_path
    for fname in {c.tf, c.path} & set(TOMLS):
        with open(os.path.join(d, fname), "w") as f:
            f.write(TOMLS[fname])
    args = list(c.args)
    if "--frames" not in args and not c.path:
        args += ["--frames", "1"]  # paravol's default is 120
    tfa = [] if c.tf is None else ["--tf", os.path.join(d, c.tf) if c.tf.endswith(".toml") else c.tf]
    patha = ["--path", os.path.join(d, c.path)] if c.path else []
    pv = os.path.join(d, "pv")
    cmd = [PARAVOL, "render", "--input", in_path, "--out", pv, "--no-gif"] + tfa + patha + args
    t = time.time()
    r = subprocess.run(cmd, capture_output=True, text=True)
    res = dict(name=c.name, frames=[], tpv=time.time() - t, exact=c.exact, problems=[])
    log.write(f"## {c.name}\n$ {' '.join(cmd)}\nrc={r.returncode}\n{r.stderr[-2000:]}\n")
    if r.returncode != 0:
        res["problems"].append(f"paravol rc={r.returncode}: {r.stderr.strip()[-300:]}")
        return res
    pv_frames = sorted(os.listdir(pv))
    me = os.path.join(d, "indep")
    t = time.time()
    try:
        indep.main(["--input", vol_path, "--out", me] + tfa + patha + args)
    except SystemExit as e:
        res["problems"].append(f"indep.py: {e}")
        return res
    res["tme"] = time.time() - t
    tie_dirs = []
    if c.name in TIES:
        for sgn in (-1, 1):
            tie_dirs.append(os.path.join(d, f"indep_tie{sgn:+d}"))
            indep.main(["--input", vol_path, "--out", tie_dirs[-1]] + tfa + patha + args,
                       tie_shift=sgn * TIE_SHIFT)
    me_frames = sorted(f for f in os.listdir(me) if f.endswith(".png"))
    if pv_frames != me_frames:
        res["problems"].append(f"frame files differ: paravol {pv_frames[:3]}... ({len(pv_frames)}), "
                               f"docs {me_frames[:3]}... ({len(me_frames)})")
    for fn in me_frames:
        if fn not in pv_frames:
            continue
        a, info = indep.read_png(os.path.join(pv, fn))
        bad = [k for k in BAD_CHUNKS if k in info["chunks"]]
        if info["ctype"] != 2 or bad:
            res["problems"].append(f"{fn}: PNG colour type {info['ctype']}, chunks {bad} (docs: type 2, none)")
        a = a[..., :3]
        b, _ = indep.read_png(os.path.join(me, fn))
        fl = np.load(os.path.join(me, fn.replace(".png", ".npy")))
        if a.shape != b.shape:
            res["problems"].append(f"{fn}: shape {a.shape} vs {b.shape}")
            continue
        diff = np.abs(a.astype(int) - b.astype(int))
        m = dict(fn=fn, psnr=psnr(a, b), maxd=int(diff.max()), ndiff=int((diff > 0).sum()),
                 bias=float((a - np.clip(fl, 0, 1) * 255).mean()))
        if tie_dirs:
            near = diff.max(axis=2) <= 1
            for td in tie_dirs:
                bt, _ = indep.read_png(os.path.join(td, fn))
                near |= np.abs(a.astype(int) - bt.astype(int)).max(axis=2) <= 1
            m["outside_ties"] = int((~near).sum())  # pixels matching no tie decision
        res["frames"].append(m)
    return res


def verdict(c, m):
    if c.name in TIES:
        return m["psnr"] >= TIES[c.name][0] and m["outside_ties"] == 0
    return m["psnr"] >= PSNR_MIN and (not c.exact or m["maxd"] <= EXACT_MAXD)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="a representative subset (about 10 s)")
    ap.add_argument("--only", action="append", default=[], help="cases whose name contains this (repeatable)")
    ap.add_argument("--root", default=None, help="scratch directory (default: a new one under $TMPDIR)")
    ap.add_argument("--keep", action="store_true", help="keep the scratch directory")
    ap.add_argument("--json", default=None, help="write the per-frame results here")
    a = ap.parse_args()
    if not os.access(PARAVOL, os.X_OK):
        print(f"compare.py: no paravol binary at {PARAVOL} (build it, or set PARAVOL)", file=sys.stderr)
        return 2
    own_root = a.root is None
    root = tempfile.mkdtemp(prefix="indep-") if own_root else a.root
    os.makedirs(root, exist_ok=True)
    t_start = time.time()
    sel = [c for c in cases() if (not a.quick or c.quick) and (not a.only or any(s in c.name for s in a.only))]
    results = []
    ncase_fail = nframes = nframes_pass = 0
    print(f"paravol: {PARAVOL}")
    print(f"{'case':58s} {'frame':>5s} | {'PSNR dB':>8s} {'max':>4s} {'#ch≠':>5s} {'bias':>5s} | verdict")
    try:
        with open(os.path.join(root, "log.txt"), "w") as log:
            for c in sel:
                r = run_case(c, root, log)
                results.append(r)
                ok = not r["problems"]
                for m in r["frames"]:
                    v = verdict(c, m)
                    ok &= v
                    nframes += 1
                    nframes_pass += v
                    tag = "pass" if v else "FAIL"
                    if c.name in TIES:
                        tag += (f" (f32 tie: >= {TIES[c.name][0]:g} dB, {m['outside_ties']} pixels "
                                "outside the tie decisions)")
                    elif c.exact:
                        tag += " (exact)"
                    print(f"{c.name:58s} {m['fn'][6:10]:>5s} | {m['psnr']:8.2f} {m['maxd']:4d} {m['ndiff']:5d} "
                          f"{m['bias']:5.2f} | {tag}")
                for p in r["problems"]:
                    print(f"{c.name:58s} {'':>5s} | FAIL: {p}")
                ncase_fail += not ok
                sys.stdout.flush()
    finally:
        if a.json:
            with open(a.json, "w") as f:
                json.dump(results, f, indent=1, default=str)
        if own_root and not a.keep:
            shutil.rmtree(root, ignore_errors=True)
        elif a.keep:
            print(f"scratch kept in {root}")
    kind = "selected" if a.only else ("quick" if a.quick else "full")
    print(f"{kind} run: cases passing {len(sel) - ncase_fail}/{len(sel)}, "
          f"frames passing {nframes_pass}/{nframes}, {time.time() - t_start:.1f} s wall "
          f"(pass: PSNR >= {PSNR_MIN:g} dB over 8-bit RGB; exact cases also max diff <= {EXACT_MAXD} level; "
          f"documented f32 ties: their stated floor)")
    return 1 if ncase_fail else 0


if __name__ == "__main__":
    sys.exit(main())
