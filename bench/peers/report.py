#!/usr/bin/env python3
"""Joins the three renderers' JSON from one bench/peers/run.sh run into
results.json and prints the table: renderer, ms/frame median (p10-p90),
and paravol's speed ratio to it (peer median / paravol median) beside the
DESIGN §7 target."""

import argparse
import datetime
import json
import os
import platform
import subprocess

CASE = "capsid256 a0.01 trilinear+shading"
# The same case with `[sampling] quality = "preclassified"` (issue 12): a
# second paravol row when bench render printed it.
PRE_CASE = CASE + " preclassified"
# And with `quality = "quantised"` (preclassified + quantised normals).
QUANT_CASE = CASE + " quantised"
# The paravol rows beside the default: (case, renderer label, short name).
VARIANTS = [(PRE_CASE, "paravol-pre", "preclassified"), (QUANT_CASE, "paravol-quant", "quantised")]
TARGETS = {"vtk": 10.0, "volpack": 3.0}


def cpu_model():
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def git_head(root):
    try:
        head = subprocess.run(
            ["git", "-C", root, "rev-parse", "--short", "HEAD"], capture_output=True, text=True, check=True
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "-C", root, "status", "--porcelain", "--untracked-files=no"],
            capture_output=True,
            text=True,
            check=True,
        ).stdout.strip()
        return head + ("+dirty" if dirty else "")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    for name in ("out", "paravol", "vtk", "volpack", "sha256", "load-before", "load-after", "root"):
        ap.add_argument("--" + name, required=True)
    args = ap.parse_args()

    with open(args.paravol) as f:
        cases = json.load(f)
    pv = next((c for c in cases if c["case"]["name"] == CASE), None)
    if pv is None:
        raise SystemExit(f"report: paravol bench render printed no case named {CASE!r}")
    with open(args.vtk) as f:
        vtk = json.load(f)
    with open(args.volpack) as f:
        vp = json.load(f)

    pv_ms = pv["ms_per_frame"]
    rows = [
        {
            "renderer": "paravol",
            "method": "paravol bench render, case " + CASE,
            "threads": pv["threads"],
            "frames": pv_ms["n"],
            "ms_per_frame": {k: pv_ms[k] for k in ("median", "p10", "p90", "min", "max")},
            "samples_per_frame": pv["samples_per_frame"],
        },
        {
            "renderer": "vtk",
            "method": vtk["method"] + " (VTK " + vtk["vtk_version"] + ", " + vtk["window"] + ")",
            "threads": vtk["threads"],
            "frames": vtk["frames"],
            "ms_per_frame": vtk["ms_per_frame"],
            "mapper_ms_per_frame_median": vtk["mapper_ms_per_frame_median"],
        },
        {
            "renderer": "volpack",
            "method": vp["method"],
            "threads": vp["threads"],
            "frames": vp["frames"],
            "ms_per_frame": vp["ms_per_frame"],
            "classify_ms": vp["classify_ms"],
            "normals_ms": vp["normals_ms"],
        },
    ]
    variants = []
    for case_name, label, short in VARIANTS:
        found = next((c for c in cases if c["case"]["name"] == case_name), None)
        if found is None:
            continue
        ms = found["ms_per_frame"]
        rows.insert(
            1 + len(variants),
            {
                "renderer": label,
                "method": "paravol bench render, case " + case_name,
                "threads": found["threads"],
                "frames": ms["n"],
                "ms_per_frame": {k: ms[k] for k in ("median", "p10", "p90", "min", "max")},
                "samples_per_frame": found["samples_per_frame"],
            },
        )
        variants.append((short, ms["median"]))
    base = pv_ms["median"]
    for r in rows:
        r["paravol_speedup"] = r["ms_per_frame"]["median"] / base
        if r["renderer"] in TARGETS:
            r["target_speedup"] = TARGETS[r["renderer"]]
            r["target_met"] = r["paravol_speedup"] >= TARGETS[r["renderer"]]

    load_before = [float(x) for x in args.load_before.split()]
    load_after = [float(x) for x in args.load_after.split()]
    ncpu = os.cpu_count() or 1
    result = {
        "case": {
            "volume": "capsid 256^3 u8 (paravol convert --scene capsid --size 256, as raw)",
            "volume_sha256": args.sha256,
            "image": [256, 256],
            "path": "orthographic orbit about y, 1 degree steps from 0, elevation 20 degrees, one pixel per voxel",
            "transfer_function": "opacity 0 to 40, linear to 0.01 at 128, flat to 255; colour 0.5*(0.6,0.8,1.0) at 0 to (0.6,0.8,1.0) at 255",
            "shading": "Phong, ambient 0.25, diffuse 0.6, specular 0.3, shininess 16, three camera lights",
            "warmup": vtk["warmup"],
        },
        "machine": {
            "cpu": cpu_model(),
            "cpus": ncpu,
            "load_average_before": load_before,
            "load_average_after": load_after,
            "busy": max(load_before[0], load_after[0]) > 0.5,
        },
        "when": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "commit": git_head(args.root),
        "rows": rows,
        "images": {"paravol": "docs/peers/paravol.png", "vtk": "docs/peers/vtk.png", "volpack": "docs/peers/volpack.png"},
    }
    with open(args.out, "w") as f:
        json.dump(result, f, indent=2)
        f.write("\n")

    print()
    print(f"{'renderer':<12} {'threads':>7} {'ms/frame median (p10-p90)':>28} {'paravol speed-up':>17} {'target':>7}")
    for r in rows:
        m = r["ms_per_frame"]
        spread = f"{m['median']:.2f} ({m['p10']:.2f}-{m['p90']:.2f})"
        target = f">= {r['target_speedup']:g}x" if "target_speedup" in r else ""
        speed = "1.00x" if r["renderer"] == "paravol" else f"{r['paravol_speedup']:.2f}x"
        print(f"{r['renderer']:<12} {r['threads']:>7} {spread:>28} {speed:>17} {target:>7}")
    for short, median in variants:
        for r in rows:
            if r["renderer"] in TARGETS:
                r[f"paravol_{short}_speedup"] = r["ms_per_frame"]["median"] / median
                r[f"target_met_{short}"] = r[f"paravol_{short}_speedup"] >= TARGETS[r["renderer"]]
        print(
            f"with {short}: "
            + ", ".join(
                f"{r['renderer']} {r[f'paravol_{short}_speedup']:.2f}x" for r in rows if r["renderer"] in TARGETS
            )
        )
    busy = " (busy machine: timings are not final)" if result["machine"]["busy"] else ""
    print(
        f"\n{result['machine']['cpu']}, {ncpu} cpus, load {args.load_before} before, {args.load_after} after{busy}; "
        f"{rows[0]['frames']} frames after {vtk['warmup']} warm-up; wrote {args.out}"
    )


if __name__ == "__main__":
    main()
