"""``pose.txt`` of the C3VD layout: one line per frame, 16 comma-separated floats, ``world_T_cam``
(camera to world, mm) flattened **column-major** (translation in elements 12-14).

Reading is strict and complete: every bad line is reported (not just the first), each problem names
the source and the line (numbered from 1, blank lines counted but skipped), and a line must hold a
rigid transform (bottom row ``[0, 0, 0, 1]``, an orthonormal rotation with det +1); a row-major line
is recognised as such in the message. Pure numpy.
"""

from __future__ import annotations

import numpy as np

from colonorm.layout.codecs import DataError, _check_finite

POSE_FILE = "pose.txt"


def format_poses(world_T_cam: np.ndarray) -> str:
    """pose.txt text: one line per ``(4, 4)`` matrix, flattened column-major (translation at 12-14)."""
    m = np.asarray(world_T_cam, dtype=np.float64)
    if m.ndim != 3 or m.shape[1:] != (4, 4):
        raise ValueError(f"world_T_cam: expected shape (N, 4, 4), got {m.shape}")
    _check_finite("world_T_cam", m)
    return "".join(",".join(f"{x:.10g}" for x in p.T.reshape(-1)) + "\n" for p in m)


def relative_pose(world_T_tgt: np.ndarray, world_T_src: np.ndarray) -> np.ndarray:
    """``src_T_tgt = inv(world_T_src) @ world_T_tgt`` of two rigid ``(4, 4)`` poses (maps target-camera
    points into the source camera), float64; the inverse is the rigid ``[R^T | -R^T t]``."""
    R, t = np.asarray(world_T_src, np.float64)[:3, :3], np.asarray(world_T_src, np.float64)[:3, 3]
    inv = np.eye(4)
    inv[:3, :3], inv[:3, 3] = R.T, -R.T @ t
    return inv @ np.asarray(world_T_tgt, np.float64)


def _pose_line_problems(m: np.ndarray, where: str, rigid_tol: float) -> list[str]:
    if not np.all(np.isfinite(m)):
        return [f"{where} has NaN/inf values"]
    out = []
    if np.max(np.abs(m[3] - [0.0, 0.0, 0.0, 1.0])) > 1e-6:
        hint = " (a row-major line? C3VD stores the matrix column-major, translation in elements 12-14)" \
            if abs(m[3, 3] - 1.0) < 1e-6 else ""
        out.append(f"{where}: bottom row {np.round(m[3], 6).tolist()}, expected [0, 0, 0, 1]{hint}")
    R = m[:3, :3]
    with np.errstate(over="ignore", invalid="ignore"):  # huge entries overflow R^T R to inf/NaN: not rigid
        err = float(np.max(np.abs(R.T @ R - np.eye(3))))
        det = float(np.linalg.det(R))
    if not (err <= rigid_tol and det > 0):  # "not <=" so that NaN fails too
        out.append(f"{where}: the rotation is not orthonormal with det +1 (max |R^T R - I| = {err:.3g}, det {det:.4g})")
    return out


def _not_a_number(vals: list[str]) -> str:
    for v in vals:
        try:
            float(v)
        except ValueError:
            return v if len(v) <= 20 else v[:17] + "..."
    raise AssertionError("every value is a number")


def read_pose_lines(text: str, source: str = POSE_FILE, rigid_tol: float = 1e-3) -> tuple[list[np.ndarray | None], list[str]]:
    """Every pose line of ``text`` (None for a bad line) and every problem found (not just the first).

    A line holds 16 comma-separated floats (spaces and a trailing comma allowed), ``world_T_cam``
    column-major. Blank lines are skipped; line numbers in messages count every line of the file.
    """
    poses, problems = [], []
    for i, line in enumerate(text.splitlines()):
        if not line.strip():
            continue
        vals = [v.strip() for v in line.strip().rstrip(",").split(",")]
        if len(vals) != 16:
            problems.append(f"{source}: line {i + 1} has {len(vals)} values, expected 16")
            poses.append(None)
            continue
        try:
            m = np.array([float(v) for v in vals]).reshape(4, 4).T
        except ValueError:
            problems.append(f"{source}: line {i + 1}: {_not_a_number(vals)!r} is not a number")
            poses.append(None)
            continue
        found = _pose_line_problems(m, f"{source}: line {i + 1}", rigid_tol)
        problems += found
        poses.append(None if found else m)
    return poses, problems


def parse_poses(text: str, source: str = POSE_FILE) -> np.ndarray:
    """pose.txt text -> ``(N, 4, 4)`` float64 ``world_T_cam`` (mm), the inverse of :func:`format_poses`;
    raises :class:`DataError` listing every bad line (:func:`read_pose_lines`)."""
    poses, problems = read_pose_lines(text, source)
    if problems:
        raise DataError("; ".join(problems))
    return np.stack(poses) if poses else np.zeros((0, 4, 4))
