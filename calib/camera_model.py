"""The camera: mrcal ``.cameramodel`` files, projection and back-projection (camera frame, mm, px)."""

from __future__ import annotations

from pathlib import Path

import mrcal
import numpy as np

from calib.errors import FormatError


def read_cameramodel(path: Path | str) -> mrcal.cameramodel:
    """Read and check an mrcal ``.cameramodel``; a missing, corrupt or implausible model (a size or an
    intrinsic that is not finite or not positive) is a one-line :class:`FormatError` naming it."""
    from calib.fileformat import recover_folder

    path = Path(path)
    if path.is_dir():
        raise FormatError(f"{path}: is a folder, not a camera model")
    recover_folder(path.parent)  # a calibration killed while publishing: complete it first
    if not path.is_file():
        raise FormatError(f"{path}: no such camera model")
    try:
        model = mrcal.cameramodel(str(path))
    except Exception as e:  # mrcal raises plain Exception on a malformed model
        first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise FormatError(f"{path}: not a readable mrcal camera model ({first})") from None
    check_cameramodel(model, path)
    return model


def check_cameramodel(model: mrcal.cameramodel, path: Path | str) -> None:
    """Refuse a model whose image size is not positive or whose intrinsics are not finite, or whose focal
    lengths are not positive (one line naming ``path``, the key and the value)."""
    from calib.validate import MAX_IMAGE_SIDE, show

    size = np.asarray(model.imagersize())
    if size.shape != (2,) or not np.all((size >= 1) & (size <= MAX_IMAGE_SIDE)):
        raise FormatError(f"{path}: imagersize = {show(size)}: must be [width, height], 1..{MAX_IMAGE_SIDE} px")
    lensmodel, intr = model.intrinsics()
    intr = np.asarray(intr, dtype=float)
    if not np.all(np.isfinite(intr)):
        raise FormatError(f"{path}: intrinsics = {show(intr)}: must be finite (no NaN or infinity)")
    if not (intr[0] > 0 and intr[1] > 0):
        raise FormatError(f"{path}: intrinsics = {show(intr)}: the focal lengths fx, fy must be positive")
    extr = np.asarray(model.extrinsics_rt_fromref(), dtype=float)
    if not np.all(np.isfinite(extr)):
        raise FormatError(f"{path}: extrinsics = {show(extr)}: must be finite")


def image_size(model: mrcal.cameramodel) -> tuple[int, int]:
    """``(width, height)`` in px of the images the model describes."""
    w, h = model.imagersize()
    return int(w), int(h)


def check_image_size(model: mrcal.cameramodel, size: tuple[int, int], what: str) -> None:
    """Refuse images of another size than the camera model's, naming both sizes."""
    ms = image_size(model)
    if tuple(int(v) for v in size) != ms:
        raise FormatError(
            f"{what} has images of {size[0]}x{size[1]} px but the camera model is for "
            f"{ms[0]}x{ms[1]} px"
        )


def unproject(model: mrcal.cameramodel, pixels: np.ndarray) -> np.ndarray:
    """Unit ray directions (...,3) in the camera frame for pixel coordinates (...,2) in px.

    Lens distortion is undone through the model's full lens model (mrcal ``unproject``).
    Pixel coordinates use the centre-of-pixel convention (pixel (0,0) covers [-0.5,0.5]²).
    """
    lensmodel, intrinsics = model.intrinsics()
    v = mrcal.unproject(np.ascontiguousarray(pixels, dtype=float), lensmodel, intrinsics, normalize=True)
    return np.asarray(v)


def project(model: mrcal.cameramodel, points_cam: np.ndarray) -> np.ndarray:
    """Pixel coordinates (...,2) of camera-frame points (...,3) in mm, through the full lens model."""
    lensmodel, intrinsics = model.intrinsics()
    return np.asarray(mrcal.project(np.ascontiguousarray(points_cam, dtype=float), lensmodel, intrinsics))


def pinhole_model(
    fx: float, fy: float, cx: float, cy: float, size: tuple[int, int], distortion: np.ndarray | None = None
) -> mrcal.cameramodel:
    """A camera model from OpenCV-style intrinsics: 4, 5 or 8 distortion terms → LENSMODEL_OPENCV4/5/8.

    ``distortion`` is OpenCV's (k1, k2, p1, p2[, k3[, k4, k5, k6]]); None or all-zero → LENSMODEL_PINHOLE.
    """
    if distortion is None or not np.any(distortion):
        return mrcal.cameramodel(
            intrinsics=("LENSMODEL_PINHOLE", np.array([fx, fy, cx, cy], float)), imagersize=size
        )
    d = np.asarray(distortion, float).ravel()
    n = {4: 4, 5: 5, 8: 8}.get(d.size)
    if n is None:
        raise ValueError(f"distortion must have 4, 5 or 8 terms, got {d.size}")
    return mrcal.cameramodel(
        intrinsics=(f"LENSMODEL_OPENCV{n}", np.concatenate([[fx, fy, cx, cy], d])), imagersize=size
    )
