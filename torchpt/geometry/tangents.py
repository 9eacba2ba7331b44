"""Tangent frames for normal mapping, computed from UVs at load.

For each triangle the UV gradient gives a tangent T = dP/du and bitangent B = dP/dv
(OBJ convention: v up, so B points towards the top of the texture, as the OpenGL
normal-map convention, green = +Y = up, expects). Per vertex, the unit face tangents
and bitangents are accumulated with the corner angle as weight (as MikkTSpace
does), then T is made orthogonal to the vertex normal N (Gram–Schmidt) and the
handedness is stored as a sign: B = sign * cross(N, T). Where the UVs are degenerate
(zero UV area) the face adds nothing; a vertex with no usable tangent gets any unit
vector orthogonal to N (``orthonormal_basis``), sign +1.

Not bit-identical to MikkTSpace (which also splits vertices by tangent space), but
the same for the usual case of consistent, non-mirrored UV charts.
"""

from __future__ import annotations

import torch

from torchpt.sampling import orthonormal_basis


def _normalize(v: torch.Tensor) -> torch.Tensor:
    return v / v.norm(dim=-1, keepdim=True).clamp_min(1e-30)


def face_tangents(corners: torch.Tensor, uvs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Unit T, B (F, 3) of each triangle and whether its UV mapping is usable (F,)."""
    e1, e2 = corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]
    d1, d2 = uvs[:, 1] - uvs[:, 0], uvs[:, 2] - uvs[:, 0]
    det = d1[:, 0] * d2[:, 1] - d2[:, 0] * d1[:, 1]
    ok = det.abs() > 1e-20
    r = torch.where(ok, 1.0 / torch.where(ok, det, 1.0), 0.0)[:, None]
    t = (e1 * d2[:, 1:2] - e2 * d1[:, 1:2]) * r
    b = (e2 * d1[:, 0:1] - e1 * d2[:, 0:1]) * r
    ok = ok & (t.norm(dim=-1) > 0) & (b.norm(dim=-1) > 0)
    return _normalize(t), _normalize(b), ok


def orthonormalize(n: torch.Tensor, t: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """(N, 4): T orthogonalised against the unit normal n, with the sign of B; fallback where T vanishes."""
    t = t - n * (n * t).sum(-1, keepdim=True)
    good = t.norm(dim=-1) > 1e-12
    fallback, _ = orthonormal_basis(n)
    t = torch.where(good[:, None], _normalize(t), fallback)
    sign = torch.where((torch.linalg.cross(n, t) * b).sum(-1) < 0, -1.0, 1.0).to(t.dtype)
    return torch.cat([t, sign[:, None]], -1)


def vertex_tangents(vertices: torch.Tensor, faces: torch.Tensor, normals: torch.Tensor,
                    uvs: torch.Tensor) -> torch.Tensor:
    """Per-vertex tangents (V, 4) = (T, sign) for an indexed mesh.

    vertices (V, 3), faces (F, 3) int64, normals (V, 3) unit, uvs (V, 2).
    """
    corners = vertices[faces]  # (F, 3, 3)
    t, b, ok = face_tangents(corners, uvs[faces])
    # Corner angles as weights.
    w = []
    for k in range(3):
        a = _normalize(corners[:, (k + 1) % 3] - corners[:, k])
        c = _normalize(corners[:, (k + 2) % 3] - corners[:, k])
        w.append(torch.acos((a * c).sum(-1).clamp(-1, 1)))
    w = torch.stack(w, 1) * ok[:, None].to(vertices.dtype)  # (F, 3)
    V = vertices.shape[0]
    acc_t = torch.zeros(V, 3, dtype=vertices.dtype).index_add_(0, faces.reshape(-1),
                                                                 (w[:, :, None] * t[:, None, :]).reshape(-1, 3))
    acc_b = torch.zeros(V, 3, dtype=vertices.dtype).index_add_(0, faces.reshape(-1),
                                                                 (w[:, :, None] * b[:, None, :]).reshape(-1, 3))
    return orthonormalize(normals, acc_t, acc_b)


def corner_tangents(corners: torch.Tensor, normals: torch.Tensor, uvs: torch.Tensor) -> torch.Tensor:
    """Per-corner tangents (F, 3, 4) for a triangle soup (per-face tangents, e.g. the cube)."""
    t, b, _ = face_tangents(corners, uvs)
    F = corners.shape[0]
    n = normals.reshape(-1, 3)
    return orthonormalize(n, t[:, None].expand(F, 3, 3).reshape(-1, 3),
                          b[:, None].expand(F, 3, 3).reshape(-1, 3)).reshape(F, 3, 4)
