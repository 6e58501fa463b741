"""colonorm's data: one reader for real C3VD and simlab sequences, undistortion, frame tuples, clinical video, folds.

* :mod:`colonorm.data.c3vd`: the C3VD layout (decoders, :func:`open_sequence`, :class:`Sequence`, :class:`Frame`);
* :mod:`colonorm.data.regrid`: undistortion / resizing / cropping to a pinhole (:class:`View`, :class:`Regrid`);
* :mod:`colonorm.data.dataset`: :class:`FrameTupleDataset` (target + sources at -k, +k);
* :mod:`colonorm.data.video`: :func:`read_video` for ground-truth-free clinical video;
* :mod:`colonorm.data.folds`: the cross-validation folds (:func:`make_folds`);
* :mod:`colonorm.data.inspection`: ``colonorm inspect`` (:func:`inspect_sequence`).

Conventions: mm, OpenCV camera frame, pixel centres at integers, z-depth, unit camera-frame normals
facing the camera, ``world_T_cam`` poses; tensors ``(B, C, H, W)``, ``K`` ``(B, 3, 3)``.
"""

from colonorm.data.c3vd import (
    DEPTH_RANGE_MM,
    VIEW_TYPES,
    DataError,
    Frame,
    Sequence,
    decode_color,
    decode_depth,
    decode_mask,
    decode_normals,
    encode_depth,
    encode_normals,
    format_poses,
    frame_name,
    open_sequence,
    parse_poses,
    read_pose_lines,
    write_sequence,
)
from colonorm.data.dataset import FrameTupleDataset, TupleConfig, color_jitter, relative_pose
from colonorm.data.folds import Folds, find_sequences, load_folds, make_folds, write_folds
from colonorm.data.regrid import Regrid, View, ViewConfig, crop_frame, undistort
from colonorm.data.inspection import SequenceReport, inspect_sequence
from colonorm.data.video import VideoConfig, VideoSequence, detect_border, read_video

__all__ = [
    "DEPTH_RANGE_MM", "VIEW_TYPES", "DataError", "Folds", "Frame", "FrameTupleDataset", "Regrid", "Sequence",
    "SequenceReport", "TupleConfig", "VideoConfig", "VideoSequence", "View", "ViewConfig", "color_jitter", "crop_frame",
    "decode_color", "decode_depth", "decode_mask", "decode_normals", "detect_border", "encode_depth", "encode_normals",
    "find_sequences", "format_poses", "frame_name", "inspect_sequence", "load_folds", "make_folds", "open_sequence",
    "parse_poses", "read_pose_lines", "read_video", "relative_pose", "undistort", "write_folds", "write_sequence",
]
