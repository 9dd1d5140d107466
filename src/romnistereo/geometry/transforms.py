"""Rigid transforms between the rig frame and a camera frame.

OmniMVS stores a camera pose as a 6-vector ``[rx, ry, rz, tx, ty, tz]``: a rotation vector (axis times angle, rad)
and a translation (m), mapping camera coordinates to rig coordinates (``X_rig = R @ X_cam + t``).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch


def rotvec_to_matrix(rotvec: torch.Tensor) -> torch.Tensor:
    """Rodrigues' formula.

    Args:
        rotvec: [3] rotation vector (rad), any float dtype.

    Returns:
        [3, 3] rotation matrix of the same dtype.
    """
    theta = torch.linalg.vector_norm(rotvec)
    eye = torch.eye(3, dtype=rotvec.dtype, device=rotvec.device)
    if float(theta) < 1e-12:
        return eye
    k = rotvec / theta
    kx = torch.zeros(3, 3, dtype=rotvec.dtype, device=rotvec.device)
    kx[0, 1], kx[0, 2] = -k[2], k[1]
    kx[1, 0], kx[1, 2] = k[2], -k[0]
    kx[2, 0], kx[2, 1] = -k[1], k[0]
    return eye + torch.sin(theta) * kx + (1 - torch.cos(theta)) * (kx @ kx)


@dataclass(frozen=True)
class RigidTransform:
    """``X_out = rotation @ X_in + translation`` (metres)."""

    rotation: torch.Tensor  # [3, 3] float64
    translation: torch.Tensor  # [3] float64

    @classmethod
    def from_pose(cls, pose: list[float] | torch.Tensor) -> "RigidTransform":
        """Build from an OmniMVS pose ``[rx, ry, rz, tx, ty, tz]`` (rotation vector in rad, translation in m)."""
        p = torch.as_tensor(pose, dtype=torch.float64).reshape(6)
        return cls(rotvec_to_matrix(p[:3]), p[3:].clone())

    def inverse(self) -> "RigidTransform":
        rt = self.rotation.T
        return RigidTransform(rt, -(rt @ self.translation))

    def apply(self, points: torch.Tensor) -> torch.Tensor:
        """Transform points [..., 3] (m); the result has the points' dtype and device."""
        r = self.rotation.to(points)
        t = self.translation.to(points)
        return points @ r.T + t
