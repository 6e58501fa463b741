"""The on-disk format, written once: the one numpy-only layer that simlab and colonorm both import.

simlab writes sequences in the C3VD layout (post 05/2023 revision) and colonorm reads them, real
C3VD too, so everything both sides must agree on lives here, in one implementation:

* :mod:`colonorm.layout.codecs`: format constants, frame naming (:func:`frame_name`), the depth /
  normal / colour / mask codecs (:func:`encode_depth`, :func:`decode_depth`, ...), image bytes
  (:func:`png_bytes`, :func:`tiff_bytes`, :func:`frame_files`) and the file readers
  (:func:`read_png`, :func:`read_tiff`, :func:`read_depth`, ...);
* :mod:`colonorm.layout.predictions`: predicted depth folders (:func:`read_prediction`, ...);
* :mod:`colonorm.layout.poses`: ``pose.txt`` (:func:`format_poses`, :func:`parse_poses`, :func:`read_pose_lines`);
* :mod:`colonorm.layout.meta`: the ``meta.json`` schema (:func:`meta_entries`, :func:`read_meta`, ...);
* :mod:`colonorm.layout.cameras`: the pinhole and omnidirectional (Scaramuzza, C3VD) camera models,
  whose :meth:`~colonorm.layout.cameras.Camera.rays` takes an ``xp=`` array module (numpy, drjit for
  simlab's Mitsuba sensor, torch).

Why here. The top level is fixed (two packages), so the layer belongs to one of them:

* colonorm owns it because the format is C3VD's, and colonorm is the side that must read the real
  data set (its calibration, its ``floor`` quantisation, its affine reading); simlab is a producer
  that conforms to it. colonorm also never imports simlab (whose ``__init__`` picks a libLLVM for
  drjit), while simlab already imports torch-free colonorm modules (:mod:`colonorm.files`).
* It is a subpackage of its own, not part of :mod:`colonorm.data`, because importing
  ``colonorm.data`` loads torch (its datasets); ``colonorm/__init__.py`` imports nothing, so
  ``import colonorm.layout`` loads this package and numpy alone (OpenCV and tifffile are imported by
  the byte codecs and readers when first called). ``tests/colonorm/test_layout.py`` proves it in a
  fresh interpreter: neither torch nor mitsuba/drjit (nor cv2/tifffile) is loaded.

:mod:`colonorm.data.c3vd`, :mod:`simlab.c3vd` and :mod:`simlab.camera_config`
re-export these names where their users import them; they add only what is their own (colonorm's
:class:`~colonorm.data.c3vd.Sequence` reader, simlab's frame writer and camera config).

Conventions: mm, radians in code, OpenCV camera frame (+x right, +y down, +z forward), pixel centres
at integer coordinates, z-depth, unit camera-frame normals facing the camera, ``world_T_cam`` poses.
"""

from colonorm.layout.cameras import (
    A1_READINGS,
    AFFINE_CONVENTIONS,
    C3VD_AFFINE,
    C3VD_CALIBRATION_FILE,
    C3VD_CENTER,
    C3VD_MAX_HALF_ANGLE_DEG,
    C3VD_PINHOLE_FIT,
    C3VD_POLY,
    C3VD_SIZE,
    CAMERA_CLASSES,
    CAMERA_MODELS,
    LEGACY_AFFINE_CONVENTION,
    AffineConvention,
    Camera,
    CameraError,
    OmniCamera,
    PinholeCamera,
    affine_matrix,
    affine_values,
    c3vd_camera,
    camera_from_meta,
    camera_to_meta,
    focal_from_fov,
    parse_c3vd_calibration,
)
from colonorm.layout.codecs import (
    COLOR_ENCODINGS,
    DEPTH_RANGE_MM,
    FRAME_KINDS,
    FRAME_RE,
    KIND_EXT,
    OPTIONAL_KINDS,
    DEPTH_READINGS,
    QUANTIZERS,
    REQUIRED_KINDS,
    RESPONSE_CURVES,
    DataError,
    decode_color,
    decode_depth,
    decode_mask,
    decode_normals,
    decode_objects,
    encode_color,
    encode_depth,
    encode_mask,
    encode_normals,
    frame_files,
    frame_name,
    one_line,
    parse_frame_name,
    png_bytes,
    png_size,
    raw_depth_mm,
    read_bytes,
    read_color,
    read_depth,
    read_mask,
    read_mesh,
    read_normals,
    read_objects,
    read_png,
    read_text,
    read_tiff,
    response_decode,
    response_encode,
    srgb_decode,
    srgb_encode,
    tiff_bytes,
    to_jsonable,
)
from colonorm.layout.meta import (
    CAMERA_FRAME,
    COLOR_READINGS,
    COLON_OBJECT_ID,
    FOLDS_FORMAT,
    KNOWN_VIEW_TYPES,
    LIGHT_FORMULAS,
    LIGHT_PROFILES,
    META_FILE,
    POSE_FORMAT,
    SENSOR_FRAMES_FILE,
    UNITS,
    VIEW_TYPES,
    light_entry,
    linearize_color,
    meta_camera,
    meta_color_encoding,
    meta_entries,
    meta_response,
    meta_tissue_ids,
    meta_view_types,
    read_meta,
    read_sensor_frames,
)
from colonorm.layout import predictions
from colonorm.layout.poses import POSE_FILE, format_poses, parse_poses, read_pose_lines, relative_pose
from colonorm.layout.predictions import decode_prediction, prediction_frames, read_prediction

__all__ = [
    "A1_READINGS", "AFFINE_CONVENTIONS", "C3VD_AFFINE", "C3VD_CALIBRATION_FILE", "C3VD_CENTER", "DEPTH_READINGS", "C3VD_MAX_HALF_ANGLE_DEG", "C3VD_PINHOLE_FIT", "C3VD_POLY",
    "C3VD_SIZE", "CAMERA_CLASSES", "CAMERA_FRAME", "COLON_OBJECT_ID", "CAMERA_MODELS", "COLOR_ENCODINGS", "COLOR_READINGS", "DEPTH_RANGE_MM", "FOLDS_FORMAT", "FRAME_KINDS",
    "FRAME_RE", "KIND_EXT", "KNOWN_VIEW_TYPES", "LEGACY_AFFINE_CONVENTION", "LIGHT_FORMULAS", "LIGHT_PROFILES",
    "META_FILE", "OPTIONAL_KINDS", "POSE_FILE", "POSE_FORMAT", "QUANTIZERS", "REQUIRED_KINDS", "RESPONSE_CURVES", "SENSOR_FRAMES_FILE", "UNITS", "VIEW_TYPES",
    "AffineConvention", "Camera", "CameraError", "DataError", "OmniCamera", "PinholeCamera", "affine_matrix",
    "affine_values", "c3vd_camera", "camera_from_meta", "camera_to_meta", "decode_color", "decode_depth", "decode_mask",
    "decode_normals", "decode_objects", "decode_prediction", "encode_color", "encode_depth", "encode_mask", "encode_normals", "focal_from_fov", "format_poses",
    "frame_files", "frame_name", "light_entry", "linearize_color", "meta_camera", "meta_color_encoding", "meta_entries", "meta_response",
    "meta_tissue_ids", "meta_view_types", "read_sensor_frames",
    "one_line", "parse_c3vd_calibration", "parse_frame_name", "parse_poses", "png_bytes", "prediction_frames", "predictions", "png_size", "raw_depth_mm", "read_bytes", "read_color",
    "read_depth", "read_mask", "read_meta", "read_mesh", "read_normals", "read_objects", "read_png", "read_pose_lines", "read_prediction", "read_text", "read_tiff", "relative_pose",
    "response_decode", "response_encode", "srgb_decode", "srgb_encode", "tiff_bytes", "to_jsonable",
]
