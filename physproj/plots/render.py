"""Off-screen pyvista renders of both motions in one scene.

Headless: no display is needed. With no ``DISPLAY`` / ``WAYLAND_DISPLAY`` on Linux, VTK is told to
open an EGL window (``VTK_DEFAULT_OPENGL_WINDOW=vtkEGLRenderWindow``) instead of first trying X;
the VTK wheels' EGL window runs on Mesa's software rasteriser (llvmpipe) through the system's
``libEGL.so.1`` (Debian/Ubuntu packages ``libegl1 libegl-mesa0 libgl1-mesa-dri``), or on a GPU driver.

Scene: a translucent floor with a 0.5 m grid (translucent so parts below it stay visible), the
``before`` figure in orange-red and the ``after`` figure in blue, feet green while in contact,
everything below ``z = 0`` magenta. The camera looks from the walker's front-right at a fixed
angle (from the clip's overall travel direction) and follows the root.
"""

from __future__ import annotations

import os
import sys
from typing import Any

import numpy as np

from ..errors import UsageError
from . import style
from .geometry import SkeletonFigure
from .scene import DiffScene, Track

__all__ = ["Renderer", "LAYOUTS", "configure_headless"]

LAYOUTS = ("overlay", "side")


def configure_headless() -> None:
    """Prefer VTK's EGL window when there is no display (saves a failed X connection and its warning)."""
    if sys.platform.startswith("linux") and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        os.environ.setdefault("VTK_DEFAULT_OPENGL_WINDOW", "vtkEGLRenderWindow")


def _travel_direction(root_xy: np.ndarray) -> np.ndarray:
    """Unit horizontal direction of travel: start-to-end, else the path's principal axis, else +x."""
    d = root_xy[-1] - root_xy[0]
    if np.linalg.norm(d) > 0.3:
        return d / np.linalg.norm(d)
    c = root_xy - root_xy.mean(axis=0)
    if len(c) > 2 and np.ptp(c, axis=0).max() > 0.3:
        w, v = np.linalg.eigh(c.T @ c)
        return v[:, -1]
    return np.array([1.0, 0.0])


class _TrackFigure:
    """Per-frame vertices and colours of one track (skeleton tubes or humanoid geoms)."""

    def __init__(self, track: Track, scene: DiffScene, color: tuple[int, int, int], offset: np.ndarray):
        self.track, self.offset = track, offset
        self.color = np.array(color, np.uint8)
        self.contact = np.array(style.CONTACT, np.uint8)
        h = scene.body_height
        self.humanoid = scene.humanoid if track.qpos is not None else None
        if self.humanoid is None:
            feet_joints = [j for g in track.feet for j in g.joints]
            self.fig = SkeletonFigure(track.skeleton.parents, feet_joints, 0.016 * h, 0.024 * h)
            self.faces = self.fig.faces
            joint_group = np.full(track.skeleton.num_joints, -1)
            for gi, g in enumerate(track.feet):
                joint_group[list(g.joints)] = gi
            vj = self.fig.vertex_joint
            self.vertex_group = np.where(vj >= 0, joint_group[np.maximum(vj, 0)], -1)
            self.geom_contact = None
        else:
            hum = self.humanoid
            self.faces = hum.faces
            names = [g.name for g in track.feet]
            geom_group = np.array([names.index(s) if s in names else -1 for s in hum.foot_side])
            self.vertex_group = geom_group[hum.owner]
            # foot geoms whose side names no foot group: in contact when touching the floor
            unknown = np.array([s is not None and s not in names for s in hum.foot_side])
            self.geom_contact = (hum.geom_lowest(track.geom_xpos, track.geom_xmat) < 0.02) & unknown
        self.num_points = len(self.vertex_group)

    def frame(self, t: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """``points (P, 3)``, ``normals (P, 3)``, ``rgb (P, 3) uint8`` and ``depth (P,)`` at frame ``t``.

        ``depth`` decides what is below the floor (``< 0``). Humanoid geoms are the body's real
        surface, so it is the vertex height. Tubes and spheres are only markers around the joints,
        so it is the height of the skeleton itself: a joint's sphere turns magenta when the joint is
        below the floor, a bone from where its centre line crosses the floor; a toe joint resting 2 cm
        above the floor stays unmarked although its 5 cm sphere dips below.
        """
        tr = self.track
        if self.humanoid is None:
            pts, nrm = self.fig.pose(tr.positions[t])
            depth = self.fig.centre_heights(tr.positions[t])
        else:
            pts, nrm = self.humanoid.pose(tr.geom_xpos[t], tr.geom_xmat[t])
            depth = pts[:, 2]
        grp_contact = np.concatenate([tr.contacts[t], [False]])  # index -1 -> False
        in_contact = grp_contact[self.vertex_group]
        if self.geom_contact is not None:
            in_contact |= self.geom_contact[t][self.humanoid.owner]
        rgb = np.where(in_contact[:, None], self.contact, self.color)
        return pts + self.offset, nrm, rgb, depth


class Renderer:
    """One off-screen plotter, reused for every frame.

    Args:
        scene: what to draw.
        size: ``(width, height)`` pixels.
        layout: ``"overlay"`` (both figures where they are) or ``"side"`` (``after`` moved
            sideways on screen by about half a body height, so neither hides the other).
        legend: draw a colour legend in the image (the filmstrip draws its own instead).
        anti_alias: 4x MSAA (slower on software rendering).
    """

    def __init__(
        self,
        scene: DiffScene,
        size: tuple[int, int] = (640, 360),
        *,
        layout: str = "overlay",
        legend: bool = False,
        anti_alias: bool = True,
    ):
        if layout not in LAYOUTS:
            raise UsageError(f"unknown layout {layout!r}; choose one of: {', '.join(LAYOUTS)}")
        configure_headless()
        import pyvista as pv
        import vtk

        self._vtk = vtk
        self.scene = scene
        self.size = (int(size[0]), int(size[1]))
        h = scene.body_height
        root_xy = scene.before.root[:, :2]
        self.forward = _travel_direction(root_xy)
        left = np.array([-self.forward[1], self.forward[0]])
        # front-right three-quarter view, 15 degrees above the horizon
        horiz = -left + 0.6 * self.forward
        horiz /= np.linalg.norm(horiz)
        el = np.radians(15.0)
        self.view = np.array([horiz[0] * np.cos(el), horiz[1] * np.cos(el), np.sin(el)])
        aspect = self.size[0] / self.size[1]
        # 30 degree vertical field at 3 body heights: 1.6 body heights in view (portrait: widened)
        self.distance = 3.0 * h * max(1.0, 0.75 / aspect)
        self.focus_z = 0.42 * h
        screen_right = np.array([-self.view[1], self.view[0], 0.0])
        screen_right /= np.linalg.norm(screen_right)
        self.screen_right = screen_right
        self.aspect = aspect
        offset = screen_right * 0.55 * h if layout == "side" else np.zeros(3)
        self.offset = offset

        pl = pv.Plotter(off_screen=True, window_size=list(self.size))
        self.pl = pl
        pl.set_background(np.array(style.BACKGROUND) / 255.0)
        self._add_floor(pv, offset)
        self.figures = [
            _TrackFigure(scene.before, scene, style.BEFORE, np.zeros(3)),
            _TrackFigure(scene.after, scene, style.AFTER, offset),
        ]
        self._bodies = [self._body_actor(f) for f in self.figures]
        # where the two figures coincide (parts the projection left alone) draw after on top
        # instead of letting the depth test flicker between them. The switch is global in VTK:
        # close() puts the previous setting back.
        self._prev_resolve = vtk.vtkMapper.GetResolveCoincidentTopology()
        vtk.vtkMapper.SetResolveCoincidentTopologyToPolygonOffset()
        for key in ("above", "below"):
            self._bodies[1][key].SetRelativeCoincidentTopologyPolygonOffsetParameters(-4.0, -400.0)
        fs = max(7, self.size[1] // 40)
        self.label = pl.add_text("", position=(6, self.size[1] - 6 - int(1.7 * fs)), font_size=fs, color="black")
        if legend:
            pl.add_legend(
                labels=[
                    [style.LABELS["before"], np.array(style.BEFORE) / 255],
                    [style.LABELS["after"], np.array(style.AFTER) / 255],
                    ["foot contact", np.array(style.CONTACT) / 255],
                    ["below floor", np.array(style.PENETRATION) / 255],
                ],
                bcolor="white",
                face="rectangle",
                size=(0.36, 0.2),
                loc="upper right",
            )
        if anti_alias:
            try:
                pl.enable_anti_aliasing("msaa", multi_samples=4)
            except Exception:  # some GL drivers refuse MSAA; plain rendering is fine
                pass
        cam = pl.camera
        cam.up = (0.0, 0.0, 1.0)
        cam.view_angle = 30.0

    # -------------------------------------------------------------- scene pieces
    def _add_floor(self, pv: Any, offset: np.ndarray) -> None:
        s = self.scene
        xy = np.concatenate([s.before.root[:, :2], s.after.root[:, :2], s.after.root[:, :2] + offset[:2]])
        m = 1.5 + 1.5 * s.body_height
        lo = np.floor((xy.min(axis=0) - m) / 0.5) * 0.5
        hi = np.ceil((xy.max(axis=0) + m) / 0.5) * 0.5
        c = (lo + hi) / 2
        plane = pv.Plane(center=(c[0], c[1], 0.0), direction=(0, 0, 1), i_size=hi[0] - lo[0], j_size=hi[1] - lo[1])
        self.pl.add_mesh(plane, color=np.array(style.FLOOR) / 255, opacity=0.35, lighting=False)
        segs = []
        for x in np.arange(lo[0], hi[0] + 1e-9, 0.5):
            segs.append(((x, lo[1]), (x, hi[1])))
        for y in np.arange(lo[1], hi[1] + 1e-9, 0.5):
            segs.append(((lo[0], y), (hi[0], y)))
        pts = np.array([[a[0], a[1], 0.002] for seg in segs for a in seg])
        lines = np.hstack([[2, 2 * i, 2 * i + 1] for i in range(len(segs))])
        self.pl.add_mesh(pv.PolyData(pts, lines=lines), color=np.array(style.GRID) / 255, line_width=1, lighting=False)

    def _body_actor(self, fig: _TrackFigure) -> dict:
        vtk = self._vtk
        from vtkmodules.util.numpy_support import numpy_to_vtk, numpy_to_vtkIdTypeArray

        poly = vtk.vtkPolyData()
        points = vtk.vtkPoints()
        points.SetData(numpy_to_vtk(np.zeros((fig.num_points, 3)), deep=True))
        poly.SetPoints(points)
        cells = vtk.vtkCellArray()
        F = len(fig.faces)
        offsets = numpy_to_vtkIdTypeArray(np.arange(0, 3 * F + 1, 3, dtype=np.int64), deep=True)
        conn = numpy_to_vtkIdTypeArray(fig.faces.astype(np.int64).ravel(), deep=True)
        cells.SetData(offsets, conn)
        poly.SetPolys(cells)
        clip = vtk.vtkClipPolyData()  # no clip function: splits at the active scalars ("depth") = 0
        clip.SetValue(0.0)
        clip.SetInputData(poly)
        clip.GenerateClippedOutputOn()

        def actor(color_by_array: bool) -> Any:
            mapper = vtk.vtkPolyDataMapper()
            a = vtk.vtkActor()
            a.SetMapper(mapper)
            prop = a.GetProperty()
            prop.SetAmbient(0.3)
            prop.SetDiffuse(0.75)
            prop.SetSpecular(0.15)
            prop.SetSpecularPower(20)
            prop.SetInterpolationToPhong()
            if color_by_array:
                mapper.SetScalarModeToUsePointFieldData()
                mapper.SelectColorArray("rgb")
                mapper.SetColorModeToDirectScalars()
                mapper.ScalarVisibilityOn()
            else:  # below the floor: nearly flat-lit so it reads as a highlight, not as shading
                mapper.ScalarVisibilityOff()
                prop.SetColor(*(np.array(style.PENETRATION) / 255.0))
                prop.SetAmbient(0.7)
                prop.SetDiffuse(0.4)
                prop.SetSpecular(0.0)
            self.pl.renderer.AddActor(a)
            return a, mapper

        above, above_mapper = actor(True)
        below, below_mapper = actor(False)
        return {"poly": poly, "clip": clip, "above": above_mapper, "below": below_mapper, "below_actor": below}

    def _update_body(self, body: dict, pts: np.ndarray, nrm: np.ndarray, rgb: np.ndarray, depth: np.ndarray) -> None:
        from vtkmodules.util.numpy_support import numpy_to_vtk

        poly = body["poly"]
        poly.GetPoints().SetData(numpy_to_vtk(np.ascontiguousarray(pts, float), deep=True))
        n = numpy_to_vtk(np.ascontiguousarray(nrm, np.float32), deep=True)
        n.SetName("Normals")
        poly.GetPointData().SetNormals(n)
        c = numpy_to_vtk(np.ascontiguousarray(rgb, np.uint8), deep=True)
        c.SetName("rgb")
        poly.GetPointData().AddArray(c)
        d = numpy_to_vtk(np.ascontiguousarray(depth, float), deep=True)
        d.SetName("depth")
        poly.GetPointData().SetScalars(d)
        poly.Modified()
        if depth.min() < 0.0:
            body["clip"].Update()
            above = self._vtk.vtkPolyData()
            above.DeepCopy(body["clip"].GetOutput())
            below = self._vtk.vtkPolyData()
            below.DeepCopy(body["clip"].GetClippedOutput())
            body["above"].SetInputData(above)
            body["below"].SetInputData(below)
            body["below_actor"].VisibilityOn()
        else:
            body["above"].SetInputData(poly)
            body["below_actor"].VisibilityOff()

    # -------------------------------------------------------------- frames
    def fit_distances(self) -> np.ndarray:
        """``(T,)`` camera distance per frame that keeps both figures in view when they drift apart."""
        s = self.scene
        sep = (s.after.root[:, :2] + self.offset[:2] - s.before.root[:, :2]) @ self.screen_right[:2]
        half_width = np.abs(sep) / 2 + 0.35 * s.body_height
        need = half_width / (self.aspect * np.tan(np.radians(15.0)))
        return np.maximum(self.distance, need)

    def set_frame(
        self, t: int, focus_xy: np.ndarray | None = None, label: str | None = None, distance: float | None = None
    ) -> None:
        """Pose both figures at frame ``t``; the camera looks at ``focus_xy`` (default: the roots'
        midpoint) from ``distance`` (default: the standard distance, widened to fit both figures)."""
        for fig, body in zip(self.figures, self._bodies, strict=True):
            self._update_body(body, *fig.frame(t))
        if focus_xy is None:
            s = self.scene
            focus_xy = (s.before.root[t, :2] + s.after.root[t, :2] + self.offset[:2]) / 2
        focal = np.array([focus_xy[0], focus_xy[1], self.focus_z])
        cam = self.pl.camera
        cam.focal_point = tuple(focal)
        if distance is None:
            distance = float(self.fit_distances()[t])
        cam.position = tuple(focal + distance * self.view)
        cam.up = (0.0, 0.0, 1.0)
        self.pl.renderer.ResetCameraClippingRange()
        if label is None:
            label = f"t = {self.scene.times[t]:.2f} s   frame {t + 1}/{self.scene.num_frames}"
        self.label.input = label

    def render(
        self, t: int, focus_xy: np.ndarray | None = None, label: str | None = None, distance: float | None = None
    ) -> np.ndarray:
        """``(H, W, 3) uint8`` image of frame ``t`` (arguments as :meth:`set_frame`)."""
        self.set_frame(t, focus_xy, label, distance)
        self.pl.render()
        img = self.pl.screenshot(return_img=True)
        return np.ascontiguousarray(img[..., :3])

    def close(self) -> None:
        self.pl.close()
        self._vtk.vtkMapper.SetResolveCoincidentTopology(self._prev_resolve)

    def __enter__(self) -> Renderer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
