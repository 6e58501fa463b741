"""Evaluation pictures: depth and error maps (matplotlib, Agg canvas) and meshes side by side (pyvista off-screen).

Every function writes one PNG atomically and returns its path. A failure to draw or render raises
:class:`PictureError` naming the picture and the cause (e.g. no OpenGL for pyvista), so callers can
report it and carry on (``colonorm evaluate --no-figures`` skips pictures altogether).
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from colonorm.files import atomic_write_bytes
from colonorm.layout.drawing import DEPTH_CMAP, ERROR_CMAP, ERROR_MAX


class PictureError(RuntimeError):
    """A picture could not be drawn or rendered; the message names the file and the cause."""


def _figure(width_in: float, height_in: float):
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width_in, height_in), dpi=100)
    FigureCanvasAgg(fig)
    return fig


def _save(fig, path: Path) -> Path:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", bbox_inches="tight")
    atomic_write_bytes(path, buf.getvalue())
    return path


def depth_error_figure(path, gt_mm, pred_mm, title: str = "", rgb=None, max_mm: float | None = None,
                       max_rel: float = ERROR_MAX) -> Path:
    """Ground-truth depth, (scaled) predicted depth and |pred - gt| / gt side by side.

    ``gt_mm``, ``pred_mm``: ``(H, W)`` z-depth in mm (0 = none); ``rgb``: optional ``(H, W, 3)`` float
    image shown first. Invalid ground truth (outside (0, 100) mm) is drawn blank in the error map. Depth in
    the lab's depth colour map (near = bright), the error in its error map (:mod:`colonorm.layout.drawing`).
    """
    path = Path(path)
    try:
        gt = np.asarray(gt_mm, dtype=np.float64)
        pred = np.asarray(pred_mm, dtype=np.float64)
        if gt.shape != pred.shape or gt.ndim != 2:
            raise ValueError(f"gt_mm and pred_mm: expected two (H, W) arrays of one shape, got {gt.shape} and {pred.shape}")
        valid = (gt > 0) & (gt < 100) & (pred > 0)
        vmax = max_mm if max_mm is not None else float(np.percentile(gt[valid], 98)) if valid.any() else 100.0
        err = np.where(valid, np.abs(pred - gt) / np.where(gt > 0, gt, 1), np.nan)
        panels = ([("image", rgb, None)] if rgb is not None else []) + [
            ("ground truth depth (mm)", np.where(gt > 0, gt, np.nan), (f"{DEPTH_CMAP}_r", 0, vmax)),
            ("predicted depth, scaled (mm)", np.where(pred > 0, pred, np.nan), (f"{DEPTH_CMAP}_r", 0, vmax)),
            (f"abs rel error (mean {np.nanmean(err) if valid.any() else float('nan'):.3f})", err, (ERROR_CMAP, 0, max_rel)),
        ]
        fig = _figure(3.2 * len(panels), 3.0)
        for k, (name, img, cmap) in enumerate(panels):
            ax = fig.add_subplot(1, len(panels), k + 1)
            if cmap is None:
                ax.imshow(np.clip(np.asarray(img), 0, 1))
            else:
                im = ax.imshow(img, cmap=cmap[0], vmin=cmap[1], vmax=cmap[2])
                fig.colorbar(im, ax=ax, fraction=0.046, pad=0.04)
            ax.set_title(name, fontsize=8)
            ax.axis("off")
        if title:
            fig.suptitle(title, fontsize=9)
        return _save(fig, path)
    except Exception as e:  # noqa: BLE001 - any drawing failure becomes one clear error
        raise PictureError(f"{path.name}: could not draw the depth/error figure ({type(e).__name__}: {e})") from e


def screenshot_png(img: np.ndarray) -> bytes:
    """PNG bytes of a pyvista screenshot ``(H, W, 3 or 4)`` RGB(A) uint8."""
    import cv2

    ok, png = cv2.imencode(".png", np.ascontiguousarray(img[..., :3][..., ::-1]))
    if not ok:
        raise RuntimeError("PNG encoding failed")
    return png.tobytes()


def _polydata(mesh):
    import pyvista as pv

    faces = np.asarray(mesh.faces, dtype=np.int64)
    return pv.PolyData(np.asarray(mesh.vertices, dtype=np.float64),
                       np.concatenate([np.full((len(faces), 1), 3, dtype=np.int64), faces], 1).reshape(-1))


def _side_view(mesh):
    """Camera (position, focal point, up) looking at ``mesh`` from the side: across its longest axis."""
    v = np.asarray(mesh.vertices, dtype=np.float64)
    c = v.mean(0)
    _, s, Vt = np.linalg.svd(v - c, full_matrices=False)
    extent = float(np.ptp((v - c) @ Vt[0])) if len(v) > 1 else 1.0
    return [tuple(c + 2.2 * max(extent, 1e-3) * Vt[2]), tuple(c), tuple(Vt[1])]


def _bounds(meshes) -> list[float]:
    """(xmin, xmax, ymin, ymax, zmin, zmax) of every vertex of ``meshes``."""
    v = np.concatenate([np.asarray(m.vertices, dtype=np.float64) for m in meshes])
    lo, hi = v.min(0), v.max(0)
    return [lo[0], hi[0], lo[1], hi[1], lo[2], hi[2]]


def mesh_pair_picture(path, recon_mesh, gt_mesh, title: str = "", camera_centres=None, size=(1200, 600),
                      face_colors=None) -> Path:
    """The reconstruction (left) beside the ground truth (right), same viewpoint, rendered off-screen by pyvista.

    ``camera_centres``: optional ``(N, 3)`` trajectory drawn in both views. ``face_colors``: optional
    ``(F, 3|4)`` uint8 colours of ``gt_mesh``'s faces (e.g. coverage status) instead of a flat colour.
    """
    path = Path(path)
    try:
        import pyvista as pv
        from vtkmodules.vtkCommonCore import vtkLogger

        # off-screen rendering needs no X server: VTK's warning that it found none would land in the progress line
        vtkLogger.SetStderrVerbosity(vtkLogger.VERBOSITY_ERROR)
        plotter = pv.Plotter(off_screen=True, shape=(1, 2), window_size=list(size))
        try:
            for col, (mesh, name, colour) in enumerate(((recon_mesh, "reconstruction", "tan"), (gt_mesh, "ground truth", "lightsteelblue"))):
                plotter.subplot(0, col)
                if mesh is not None and len(mesh.faces):
                    poly = _polydata(mesh)
                    if col == 1 and face_colors is not None:
                        poly.cell_data["colors"] = np.asarray(face_colors, dtype=np.uint8)[:, :3]
                        plotter.add_mesh(poly, scalars="colors", rgb=True)
                    else:
                        plotter.add_mesh(poly, color=colour, smooth_shading=True)
                if camera_centres is not None and len(camera_centres) > 1:
                    plotter.add_mesh(pv.lines_from_points(np.asarray(camera_centres, dtype=np.float64)), color="red", line_width=3)
                plotter.add_text(f"{name}" + (f": {title}" if title and col == 0 else ""), font_size=9)
            # the same camera in both views (not one shared camera: each view fits its clipping range to what
            # it shows), looking across the ground truth and far enough back to hold both meshes with a margin
            both = [m for m in (gt_mesh, recon_mesh) if m is not None and len(m.faces)]
            for col in range(2 if both else 0):
                plotter.subplot(0, col)
                plotter.camera_position = _side_view(both[0])
                plotter.reset_camera(bounds=_bounds(both))
                plotter.camera.zoom(0.85)
            img = plotter.screenshot(None, return_img=True)
        finally:
            plotter.close()
        atomic_write_bytes(path, screenshot_png(img))
        return path
    except Exception as e:  # noqa: BLE001 - pyvista/VTK raise many kinds; one clear error for callers
        raise PictureError(f"{path.name}: could not render the mesh picture with pyvista off-screen "
                           f"({type(e).__name__}: {e}); pass figures=False (--no-figures) to skip pictures") from e


__all__ = ["PictureError", "depth_error_figure", "mesh_pair_picture"]
