"""The same image with VTK's CPU ray caster: what a Python user on a CPU would
render instead (``vtkFixedPointVolumeRayCastMapper``: trilinear samples, no shading,
space leaping, early termination), set up from a pixorjax volume, camera and TF so that
the two images can be timed and compared side by side.

VTK is an optional dependency (``pip install -e '.[bench]'``); it renders off screen
(EGL or OSMesa, no display needed). The TF goes over as piecewise-linear colour and
opacity functions tabulated at ``points`` values of the original data range; the camera
as VTK's position, focal point, view up and view angle in VTK's world, where voxel
(i, j, k) lies at (i, j, k) x spacing (pixorjax's world is the volume box scaled so
that its longest side spans [-1, 1]).

Applications layer.
"""

from __future__ import annotations

import numpy as np

from pixorjax.core.camera import Camera
from pixorjax.core.tf import REFERENCE_STEP, TransferFunction, classify


def require_vtk():
    """The ``vtk`` module, or ImportError saying how to install it."""
    try:
        import vtk  # noqa: PLC0415
    except ImportError:
        raise ImportError("VTK is not installed: pip install -e '.[bench]' (or pip install "
                          "vtk)") from None
    return vtk


def tf_tables(tf: TransferFunction, value_range, points: int = 4096):
    """The TF sampled at ``points`` values spread over the original data range: (float64
    data values [P], float32 RGB [P, 3], float32 opacity [P]); RGB is the group colour
    (black where no group), opacity the TF's per-sample opacity."""
    if points < 2:
        raise ValueError(f"points must be >= 2, got {points}")
    v = np.linspace(0.0, 1.0, points, dtype=np.float32)
    ids, alpha = (np.asarray(a) for a in classify(v, tf))
    colors = np.concatenate([np.zeros((1, 3), np.float32), np.asarray(tf.colors, np.float32)])
    lo, hi = (float(x) for x in value_range)
    return lo + v.astype(np.float64) * (hi - lo), colors[ids], alpha.astype(np.float32)


def vtk_camera(volume, camera: Camera) -> dict:
    """VTK's camera of a pixorjax camera (perspective): position, focal point (the point
    the pixorjax camera looks at through the box centre's depth), view up, view angle."""
    if camera.orthographic:
        raise ValueError("camera: only perspective cameras are converted")
    ext = [max(n - 1, 1) * s for n, s in zip(volume.shape_xyz, volume.spacing, strict=True)]
    scale = max(ext) / 2.0  # VTK world units per pixorjax world unit
    centre = np.asarray(ext) / 2.0
    eye = np.asarray(camera.eye, np.float64)
    fwd = np.asarray(camera.forward, np.float64)
    depth = max(float(-eye @ fwd), 1e-6)  # the box centre's depth along the view
    return {"position": centre + scale * eye, "focal_point": centre + scale * (eye + depth * fwd),
            "view_up": np.asarray(camera.up, np.float64), "view_angle": float(camera.fov)}


class VTKRayCaster:
    """One VTK volume rendering pipeline for one volume and image size (VTK objects are
    stateful; the pixorjax side stays pure functions).

    Args:
      volume: the pixorjax volume (its original values go to VTK).
      size: (width, height) in pixels.
      sample_distance: samples per voxel edge (pixorjax's step, in voxels).
      threads: VTK's worker threads (None: VTK's default, every core).
    """

    def __init__(self, volume, size, *, sample_distance: float = 1.0, threads=None):
        vtk = require_vtk()
        from vtk.util import numpy_support  # noqa: PLC0415

        data = np.ascontiguousarray(np.asarray(volume.original_values(), np.float32))  # [Z, Y, X]
        image = vtk.vtkImageData()
        image.SetDimensions(*volume.shape_xyz)
        image.SetSpacing(*volume.spacing)
        image.GetPointData().SetScalars(numpy_support.numpy_to_vtk(data.reshape(-1), deep=1))
        self._mapper = vtk.vtkFixedPointVolumeRayCastMapper()
        self._mapper.SetInputData(image)
        self._mapper.SetAutoAdjustSampleDistances(0)
        self._mapper.SetSampleDistance(float(sample_distance))
        self._mapper.SetInteractiveSampleDistance(float(sample_distance))
        if threads is not None:
            self._mapper.SetNumberOfThreads(int(threads))
        self._prop = vtk.vtkVolumeProperty()
        self._prop.ShadeOff()
        self._prop.SetInterpolationTypeToLinear()
        # opacities per REFERENCE_STEP voxels (pixorjax.core.tf.opacity_correction)
        self._prop.SetScalarOpacityUnitDistance(REFERENCE_STEP * min(volume.spacing))
        actor = vtk.vtkVolume()
        actor.SetMapper(self._mapper)
        actor.SetProperty(self._prop)
        self._renderer = vtk.vtkRenderer()
        self._renderer.SetBackground(0.0, 0.0, 0.0)
        self._renderer.AddVolume(actor)
        self._window = vtk.vtkRenderWindow()
        self._window.SetOffScreenRendering(1)
        self._window.SetSize(int(size[0]), int(size[1]))
        self._window.AddRenderer(self._renderer)
        self._grab = vtk.vtkWindowToImageFilter()
        self._grab.SetInput(self._window)
        self._grab.SetInputBufferTypeToRGB()
        self._np = numpy_support
        self._vtk = vtk
        self.volume, self.size = volume, (int(size[0]), int(size[1]))

    def set_tf(self, tf: TransferFunction, points: int = 4096) -> None:
        """Hand ``tf`` to VTK as tabulated piecewise-linear colour and opacity."""
        x, rgb, alpha = tf_tables(tf, self.volume.value_range, points)
        color = self._vtk.vtkColorTransferFunction()
        opacity = self._vtk.vtkPiecewiseFunction()
        for xi, c, a in zip(x, rgb, alpha, strict=True):
            color.AddRGBPoint(float(xi), *(float(ci) for ci in c))
            opacity.AddPoint(float(xi), float(a))
        self._prop.SetColor(color)
        self._prop.SetScalarOpacity(opacity)

    def set_camera(self, camera: Camera) -> None:
        cam = vtk_camera(self.volume, camera)
        c = self._renderer.GetActiveCamera()
        c.SetPosition(*cam["position"])
        c.SetFocalPoint(*cam["focal_point"])
        c.SetViewUp(*cam["view_up"])
        c.SetViewAngle(cam["view_angle"])
        self._renderer.ResetCameraClippingRange()

    def render(self) -> None:
        """Ray-cast the frame (what is timed)."""
        self._window.Render()

    def image(self) -> np.ndarray:
        """float32, the last frame's RGB over black in [0, 1], top row first, [H, W, 3]."""
        self._grab.Modified()
        self._grab.Update()
        out = self._grab.GetOutput()
        w, h, _ = out.GetDimensions()
        rgb = self._np.vtk_to_numpy(out.GetPointData().GetScalars()).reshape(h, w, -1)[..., :3]
        return np.ascontiguousarray(rgb[::-1]).astype(np.float32) / 255.0
