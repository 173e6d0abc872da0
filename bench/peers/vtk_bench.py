#!/usr/bin/env python3
"""Times VTK's vtkFixedPointVolumeRayCastMapper (CPU ray casting) on the case
of `paravol bench render`: capsid 256^3 -> 256^2, opacity 0.01 per voxel,
trilinear interpolation, Phong shading with paravol's three camera lights,
an orthographic orbit about y. For bench/peers/run.sh; prints one JSON
object and writes the first measured frame as PNG.

Offscreen through OSMesa: run with VTK_DEFAULT_OPENGL_WINDOW=vtkOSOpenGLRenderWindow
(the script sets it when unset). The mapper's threads are set with
SetNumberOfThreads and capped through vtkMultiThreader's global maximum.

The time of a frame is the wall time of one vtkRenderWindow.Render(): the
ray cast, compositing the image into the OSMesa framebuffer and the (tiny)
rest of the pipeline; the mapper's own ray-cast time is reported beside it.
"""

import argparse
import json
import math
import os
import sys
import time

os.environ.setdefault("VTK_DEFAULT_OPENGL_WINDOW", "vtkOSOpenGLRenderWindow")

import numpy as np  # noqa: E402
import vtk  # noqa: E402
from vtk.util import numpy_support  # noqa: E402

# paravol's seed_tf(0.01, [0.6, 0.8, 1.0]) (src/cmd/bench.rs).
OPACITY = [(0.0, 0.0), (40.0, 0.0), (128.0, 0.01), (255.0, 0.01)]
COLOR = [(0.0, 0.3, 0.4, 0.5), (255.0, 0.6, 0.8, 1.0)]
# paravol's Shading::default (common/src/render/kernel.rs): coefficients and
# camera-space light directions (x right, y up, z towards the viewer).
AMBIENT, DIFFUSE, SPECULAR, SHININESS = 0.25, 0.6, 0.3, 16.0
LIGHTS = [(0.0, 0.0, 1.0), (-0.6, 0.6, 0.5), (0.7, 0.2, 0.4)]


def quantile(sorted_v, q):
    """Nearest rank, the rule of paravol's Spread::of: v[round((n - 1) q)]."""
    return sorted_v[int(math.floor((len(sorted_v) - 1) * q + 0.5))]


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("raw", help="NAME.raw with a NAME.json sidecar (dims, dtype u8)")
    ap.add_argument("--image", type=int, default=256)
    ap.add_argument("--frames", type=int, default=24)
    ap.add_argument("--warmup", type=int, default=3)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--start", type=float, default=0.0)
    ap.add_argument("--step", type=float, default=1.0)
    ap.add_argument("--elevation", type=float, default=20.0)
    ap.add_argument("--alpha", type=float, default=0.01, help="opacity per voxel from 128 up")
    ap.add_argument("--png", help="write the first measured frame here")
    args = ap.parse_args()

    with open(args.raw[:-4] + ".json") as f:
        side = json.load(f)
    if side.get("dtype") != "u8":
        sys.exit("vtk_bench: only u8 volumes")
    nx, ny, nz = side["dims"]
    vox = np.fromfile(args.raw, dtype=np.uint8)
    if vox.size != nx * ny * nz:
        sys.exit(f"vtk_bench: {args.raw} holds {vox.size} voxels, not {nx * ny * nz}")

    vtk.vtkMultiThreader.SetGlobalMaximumNumberOfThreads(args.threads)
    vtk.vtkMultiThreader.SetGlobalDefaultNumberOfThreads(args.threads)

    image = vtk.vtkImageData()
    image.SetDimensions(nx, ny, nz)
    image.SetSpacing(1.0, 1.0, 1.0)
    # Voxel centres at i + 0.5, as paravol's voxel space [0, dims].
    image.SetOrigin(0.5, 0.5, 0.5)
    scalars = numpy_support.numpy_to_vtk(vox, deep=True, array_type=vtk.VTK_UNSIGNED_CHAR)
    image.GetPointData().SetScalars(scalars)

    opacity = vtk.vtkPiecewiseFunction()
    for x, a in OPACITY:
        opacity.AddPoint(x, args.alpha if a > 0 else a)
    color = vtk.vtkColorTransferFunction()
    for x, r, g, b in COLOR:
        color.AddRGBPoint(x, r, g, b)
    prop = vtk.vtkVolumeProperty()
    prop.SetScalarOpacity(opacity)
    prop.SetColor(color)
    # Opacity is per unit of distance; one unit is one voxel here.
    prop.SetScalarOpacityUnitDistance(1.0)
    prop.SetInterpolationTypeToLinear()
    prop.ShadeOn()
    prop.SetAmbient(AMBIENT)
    prop.SetDiffuse(DIFFUSE)
    prop.SetSpecular(SPECULAR)
    prop.SetSpecularPower(SHININESS)

    mapper = vtk.vtkFixedPointVolumeRayCastMapper()
    mapper.SetInputData(image)
    mapper.SetNumberOfThreads(args.threads)
    # One ray per pixel and one sample per voxel length, never adjusted to
    # reach a frame rate.
    mapper.AutoAdjustSampleDistancesOff()
    mapper.LockSampleDistanceToInputSpacingOff()
    mapper.SetSampleDistance(1.0)
    mapper.SetImageSampleDistance(1.0)
    mapper.SetInteractiveSampleDistance(1.0)

    volume = vtk.vtkVolume()
    volume.SetMapper(mapper)
    volume.SetProperty(prop)

    renderer = vtk.vtkRenderer()
    renderer.SetBackground(0.0, 0.0, 0.0)
    renderer.AddVolume(volume)
    renderer.AutomaticLightCreationOff()
    renderer.RemoveAllLights()
    for i, (lx, ly, lz) in enumerate(LIGHTS):
        light = vtk.vtkLight()
        light.SetLightTypeToCameraLight()
        light.SetPosition(lx, ly, lz)
        light.SetFocalPoint(0.0, 0.0, 0.0)
        light.SetDiffuseColor(1.0, 1.0, 1.0)
        light.SetSpecularColor(1.0, 1.0, 1.0)
        # The mapper's ambient term sums the lights' ambient colours: give
        # it to one light so ambient counts once, as in paravol.
        a = 1.0 if i == 0 else 0.0
        light.SetAmbientColor(a, a, a)
        light.SetIntensity(1.0)
        renderer.AddLight(light)

    window = vtk.vtkRenderWindow()
    window.SetOffScreenRendering(1)
    window.SetSize(args.image, args.image)
    window.AddRenderer(renderer)
    window.SetMultiSamples(0)

    centre = (nx / 2.0, ny / 2.0, nz / 2.0)
    radius = 0.5 * math.sqrt(nx * nx + ny * ny + nz * nz)
    camera = renderer.GetActiveCamera()
    camera.ParallelProjectionOn()
    # Half the view height in world units: one volume side over the image,
    # one pixel per voxel, as paravol's bench.
    camera.SetParallelScale(0.5 * max(nx, ny, nz))

    def set_view(deg):
        a, e = math.radians(deg), math.radians(args.elevation)
        d = (math.sin(a) * math.cos(e), math.sin(e), math.cos(a) * math.cos(e))
        dist = 2.5 * radius
        camera.SetFocalPoint(*centre)
        camera.SetPosition(*(centre[i] + d[i] * dist for i in range(3)))
        camera.SetViewUp(0.0, 1.0, 0.0)
        renderer.ResetCameraClippingRange()

    times, mapper_times = [], []
    for i in range(args.warmup + args.frames):
        k = i if i < args.warmup else i - args.warmup
        set_view(args.start + args.step * k)
        t = time.perf_counter()
        window.Render()
        ms = (time.perf_counter() - t) * 1e3
        if i >= args.warmup:
            times.append(ms)
            mapper_times.append(mapper.GetTimeToDraw() * 1e3)
        if i == args.warmup and args.png:
            grab = vtk.vtkWindowToImageFilter()
            grab.SetInput(window)
            grab.ReadFrontBufferOff()
            grab.Update()
            writer = vtk.vtkPNGWriter()
            writer.SetFileName(args.png)
            writer.SetInputConnection(grab.GetOutputPort())
            writer.Write()

    times.sort()
    mapper_times.sort()
    result = {
        "renderer": "vtk",
        "method": "vtkFixedPointVolumeRayCastMapper (CPU ray casting), trilinear, shading on",
        "vtk_version": vtk.vtkVersion.GetVTKVersion(),
        "window": window.GetClassName(),
        "threads": mapper.GetNumberOfThreads(),
        "image": args.image,
        "dims": [nx, ny, nz],
        "frames": args.frames,
        "warmup": args.warmup,
        "ms_per_frame": {
            "median": quantile(times, 0.5),
            "p10": quantile(times, 0.1),
            "p90": quantile(times, 0.9),
            "min": times[0],
            "max": times[-1],
        },
        "mapper_ms_per_frame_median": quantile(mapper_times, 0.5),
        "png": args.png,
    }
    print(json.dumps(result))


if __name__ == "__main__":
    main()
