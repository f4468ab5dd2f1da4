"""Torch rotation helpers for the policy (rotation matrices and the 6-D two-column encoding).

Conventions: a 3-D orientation crosses into the network as a rotation matrix; its encoding is the
first two columns ``[R_x; R_y]`` stacked into 6 numbers. Quaternions appear only as the learned
offset parameters (wxyz, like `opa_tasks.poses`), converted here. 2-D orientations are angles,
encoded as ``[cos, sin]``.
"""
from __future__ import annotations

from typing import Optional

import torch

EPS = 1e-8


def safe_normalize(v: torch.Tensor, dim: int = -1, sq: Optional[torch.Tensor] = None) -> torch.Tensor:
    """Unit vectors along `dim`; a zero vector stays finite (no NaN in forward or backward).
    sq: ``(v * v).sum(dim, keepdim=True)`` where the caller has it already (two small ops fewer)."""
    if sq is None:
        sq = (v * v).sum(dim=dim, keepdim=True)
    return v / torch.sqrt(sq + EPS)


def _quadratic_form() -> torch.Tensor:
    """(16, 9): R - I (row-major) of a unit quaternion as a linear map of its products q_a q_b."""
    w, x, y, z = range(4)
    terms = [  # entry of R - I: (coefficient, a, b) of its products
        [(-2, y, y), (-2, z, z)], [(2, x, y), (-2, w, z)], [(2, x, z), (2, w, y)],
        [(2, x, y), (2, w, z)], [(-2, x, x), (-2, z, z)], [(2, y, z), (-2, w, x)],
        [(2, x, z), (-2, w, y)], [(2, y, z), (2, w, x)], [(-2, x, x), (-2, y, y)],
    ]
    M = torch.zeros(16, 9)
    for k, entry in enumerate(terms):
        for c, a, b in entry:
            M[4 * a + b, k] = c
    return M


_QUAT_FORM = _quadratic_form()
_EYE_FLAT = torch.eye(3).reshape(9)


def quat_wxyz_to_matrix(q: torch.Tensor) -> torch.Tensor:
    """(..., 4) quaternions, wxyz, any non-zero norm -> (..., 3, 3) rotation matrices.

    One product matrix and one matmul (not nine expressions of the components): the policy turns
    every node's offset into a matrix at every step, and each small torch op costs microseconds."""
    q = safe_normalize(q)
    outer = (q.unsqueeze(-1) * q.unsqueeze(-2)).reshape(q.shape[:-1] + (16,))
    form = _QUAT_FORM.to(q.dtype)
    return (outer @ form + _EYE_FLAT.to(q.dtype)).reshape(q.shape[:-1] + (3, 3))


def matrix_to_6d(R: torch.Tensor) -> torch.Tensor:
    """(..., 3, 3) -> (..., 6): the x and y columns."""
    return torch.cat([R[..., :, 0], R[..., :, 1]], dim=-1)


def gram_schmidt_6d(w: torch.Tensor) -> torch.Tensor:
    """(..., 6) summed axes -> (..., 6) orthonormal x and y axes (x normalised, y made orthogonal to x)."""
    x = safe_normalize(w[..., :3])
    y = w[..., 3:]
    y = safe_normalize(y - (x * y).sum(-1, keepdim=True) * x)
    return torch.cat([x, y], dim=-1)


def sixd_to_matrix(w: torch.Tensor) -> torch.Tensor:
    """(..., 6) orthonormal axes -> (..., 3, 3) rotation matrix (z = x cross y)."""
    x, y = w[..., :3], w[..., 3:]
    z = torch.cross(x, y, dim=-1)
    return torch.stack([x, y, z], dim=-1)


def angle_to_vec(theta: torch.Tensor) -> torch.Tensor:
    """(...,) angles -> (..., 2) unit vectors [cos, sin]."""
    return torch.stack([torch.cos(theta), torch.sin(theta)], dim=-1)


def rotation_loss(w: torch.Tensor, w_star: torch.Tensor) -> torch.Tensor:
    """Per-sample orientation loss. 3-D: 2 - <x,x*> - <y,y*> (paper eq. 7); 2-D: 1 - <w,w*>."""
    if w.shape[-1] == 6:
        return 2.0 - (w[..., :3] * w_star[..., :3]).sum(-1) - (w[..., 3:] * w_star[..., 3:]).sum(-1)
    return 1.0 - (w * w_star).sum(-1)


def translation_loss(v: torch.Tensor, v_star: torch.Tensor) -> torch.Tensor:
    """Per-sample direction loss 1 - <v, v*> (paper eq. 6)."""
    return 1.0 - (v * v_star).sum(-1)
