"""Oriented-box geometry of vehicle bodies: corners, overlap by separating axes,
the exact distance between two boxes, and the distance from a box to a disc.

A box is a pose ``(x, y, heading)`` with a ``length`` along the heading and a
``width`` across it. Every function broadcasts over leading dimensions, so one
call checks (B, N, K, T) pairs; all are plain torch without gradient needs
(the solve uses the smooth circle cover in :mod:`torchprobe.safety.layer`).
"""
from __future__ import annotations

import torch

Tensor = torch.Tensor


def box_corners(pos: Tensor, heading: Tensor, length: float | Tensor, width: float | Tensor) -> Tensor:
    """Corners (..., 4, 2), counter-clockwise, of boxes at ``pos (..., 2)`` with
    ``heading (...)`` [rad]; length / width [m] scalars or broadcastable (...)."""
    c, s = torch.cos(heading), torch.sin(heading)
    hl = torch.as_tensor(length, dtype=pos.dtype, device=pos.device) * 0.5
    hw = torch.as_tensor(width, dtype=pos.dtype, device=pos.device) * 0.5
    hl, hw = torch.broadcast_tensors(hl + 0 * c, hw + 0 * c)
    sx = torch.tensor([1.0, -1.0, -1.0, 1.0], dtype=pos.dtype, device=pos.device)
    sy = torch.tensor([1.0, 1.0, -1.0, -1.0], dtype=pos.dtype, device=pos.device)
    lx = sx * hl[..., None]  # (..., 4) in the box's frame
    ly = sy * hw[..., None]
    x = pos[..., 0, None] + c[..., None] * lx - s[..., None] * ly
    y = pos[..., 1, None] + s[..., None] * lx + c[..., None] * ly
    return torch.stack([x, y], dim=-1)


def _axes(heading: Tensor) -> Tensor:
    """The two edge normals (..., 2, 2) of boxes with ``heading (...)``."""
    c, s = torch.cos(heading), torch.sin(heading)
    return torch.stack([torch.stack([c, s], -1), torch.stack([-s, c], -1)], dim=-2)


def boxes_overlap(pos_a: Tensor, heading_a: Tensor, pos_b: Tensor, heading_b: Tensor,
                  length: float = 5.0, width: float = 2.0, margin: float = 0.0) -> Tensor:
    """Whether two boxes, each grown by ``margin`` [m] on every side, overlap
    (separating-axis test on the four edge normals). Touching counts as overlap.

    pos_*: (..., 2), heading_*: (...) broadcastable -> (...) bool.
    """
    L, W = length + 2.0 * margin, width + 2.0 * margin
    shape = torch.broadcast_shapes(pos_a.shape[:-1], heading_a.shape, pos_b.shape[:-1], heading_b.shape)
    ca = box_corners(pos_a, heading_a, L, W).expand(*shape, 4, 2)
    cb = box_corners(pos_b, heading_b, L, W).expand(*shape, 4, 2)
    axes = torch.cat([_axes(heading_a).expand(*shape, 2, 2), _axes(heading_b).expand(*shape, 2, 2)], dim=-2)
    pa = torch.einsum("...cd,...ad->...ac", ca, axes)  # (..., 4 axes, 4 corners)
    pb = torch.einsum("...cd,...ad->...ac", cb, axes)
    separated = (pa.amax(-1) < pb.amin(-1)) | (pb.amax(-1) < pa.amin(-1))
    return ~separated.any(-1)


def _point_segment_distance(p: Tensor, a: Tensor, b: Tensor) -> Tensor:
    """Distance from points p (..., 2) to segments a-b (..., 2)."""
    ab = b - a
    t = ((p - a) * ab).sum(-1) / (ab * ab).sum(-1).clamp_min(1e-12)
    closest = a + t.clamp(0.0, 1.0)[..., None] * ab
    return (p - closest).norm(dim=-1)


def box_distance(pos_a: Tensor, heading_a: Tensor, pos_b: Tensor, heading_b: Tensor,
                 length: float = 5.0, width: float = 2.0) -> Tensor:
    """Exact distance [m] between two boxes (0 where they overlap): the smallest
    corner-to-edge distance either way, which is the distance of two convex
    polygons that do not intersect.

    pos_*: (..., 2), heading_*: (...) broadcastable -> (...).
    """
    ca = box_corners(pos_a, heading_a, length, width)
    cb = box_corners(pos_b, heading_b, length, width)
    ca, cb = torch.broadcast_tensors(ca, cb)

    def corners_to_edges(p: Tensor, q: Tensor) -> Tensor:
        a, b = q, q.roll(-1, dims=-2)  # the edges of q
        d = _point_segment_distance(p[..., :, None, :], a[..., None, :, :], b[..., None, :, :])
        return d.flatten(-2).amin(-1)

    d = torch.minimum(corners_to_edges(ca, cb), corners_to_edges(cb, ca))
    overlap = boxes_overlap(pos_a, heading_a, pos_b, heading_b, length, width)
    return torch.where(overlap, torch.zeros_like(d), d)


def box_disc_distance(pos: Tensor, heading: Tensor, centre: Tensor, radius: float | Tensor,
                      length: float = 5.0, width: float = 2.0) -> Tensor:
    """Distance [m] from a box to a disc (negative inside the box's reach: the
    disc's centre closer to the box than its radius).

    pos, centre: (..., 2); heading: (...); radius scalar or (...) -> (...).
    """
    d = centre - pos
    c, s = torch.cos(heading), torch.sin(heading)
    lon = (c * d[..., 0] + s * d[..., 1]).abs() - 0.5 * length
    lat = (-s * d[..., 0] + c * d[..., 1]).abs() - 0.5 * width
    outside = torch.stack([lon.clamp_min(0.0), lat.clamp_min(0.0)], -1).norm(dim=-1)
    inside = torch.maximum(lon, lat).clamp_max(0.0)
    return outside + inside - radius
