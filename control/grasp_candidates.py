"""Candidate grasp points for grasp selection (``control.grasp``): points of the reachable tissue surface.

Candidates are vertices of the scene's display surface (``Scene.surface_vertices``), where the scenarios' own grasps
lie (``sim.scenes._on_display_surface``), not tet-mesh nodes: on the CPU liver's 16 mm grid a gripper at a node holds
that one node (``Scene.grasped_nodes``: the nodes within the 15 mm grasp radius), where one between nodes, like every
preselected grasp, holds 2 to 7, and a one-node grasp strains the tissue more for the same motion (liver_2, 10 x 10:
no node candidate reached the goal; display vertices near the target did, at peak strain 0.13-0.19).
Reachable: the node nearest the point (the one the gripper always holds) is a surface node of the manipulated body
that faces up or sideways (not its underside), is not clamped, tied to a support or next to a clamp, and the gripper
holds no tied node there; the point keeps ``clearance`` from every target and lies in the workspace. A deterministic
farthest-point sample of them, plus more sampled near the targets.
"""

from __future__ import annotations

import numpy as np

from sim.scenes import Scene


def candidate_points(scene: Scene, count: int, targets: np.ndarray | None = None, clearance: float | None = None,
                     local: int = 0, local_radius: float = 0.06) -> np.ndarray:  # fmt: skip
    """(C, 3) m: up to ``count`` reachable grasp points on the tissue surface (display-surface vertices at rest),
    a farthest-point sample, plus up to ``local`` more sampled among those within ``local_radius`` (m) of a target
    (a grasp near what is to move is the likeliest to move it); see the module docstring for what counts as
    reachable. ``targets`` (P, 3) m."""
    nodes = scene.mesh.nodes
    graspable = scene.graspable_nodes  # the nodes a gripper may hold (Scene.grasped_nodes)
    att = scene.attachments
    tied = np.unique(np.concatenate([np.asarray(att.nodes_a).ravel(), np.asarray(att.nodes_b).ravel()])).astype(int)
    surf = np.setdiff1d(graspable, tied)
    if len(scene.fixed):
        d_fixed = np.min(np.linalg.norm(nodes[surf][:, None] - nodes[scene.fixed][None], axis=2), axis=1)
        surf = surf[d_fixed > 1.5 * scene.grasp_radius]
    normal = _node_normals(scene)[surf]
    surf = surf[normal[:, 2] >= -0.3]  # not the underside (it rests on the support or the bed)
    if scene.planar and len(surf):  # one layer of a slab: the top
        surf = surf[nodes[surf, 2] >= nodes[surf, 2].max() - 1e-9]
    points = _graspable_vertices(scene, graspable, surf, tied)
    clearance = scene.grasp_radius if clearance is None else clearance
    if targets is not None and len(targets) and clearance > 0:
        d_t = np.min(np.linalg.norm(points[:, None] - np.asarray(targets)[None], axis=2), axis=1)
        points = points[d_t >= clearance]
    lo, hi = (np.asarray(b, float) for b in scene.workspace)
    points = points[np.all((points >= lo) & (points <= hi), axis=1)]
    if len(points) == 0:
        raise ValueError("no reachable grasp point on the tissue surface (all clamped, tied, underneath or too close "
                         "to a target)")  # fmt: skip
    pick = list(_farthest_points(points, count))
    if local and targets is not None and len(targets):
        d_t = np.min(np.linalg.norm(points[:, None] - np.asarray(targets)[None], axis=2), axis=1)
        near = np.setdiff1d(np.flatnonzero(d_t <= local_radius), pick)
        if len(near):
            order = near[np.argsort(d_t[near], kind="stable")]  # start at the one nearest a target
            pick += list(order[_farthest_points(points[order], local)])
    return points[np.asarray(pick, int)]


def _graspable_vertices(scene: Scene, graspable: np.ndarray, reachable: np.ndarray, tied: np.ndarray) -> np.ndarray:
    """(V', 3) m: the display-surface vertices whose nearest ``graspable`` node (the one ``Scene.grasped_nodes``
    always holds) is in ``reachable`` and at which the gripper holds no ``tied`` node (node indices)."""
    v = np.asarray(scene.surface_vertices, float)
    x = scene.mesh.nodes[graspable]
    ok, bad = np.isin(graspable, reachable), np.isin(graspable, tied)
    keep = np.zeros(len(v), bool)
    for i in range(0, len(v), 256):  # chunks: (256, N) distances at a time
        d = np.linalg.norm(v[i : i + 256, None] - x[None], axis=2)
        keep[i : i + 256] = ok[np.argmin(d, axis=1)] & ~np.any((d <= scene.grasp_radius) & bad[None], axis=1)
    return v[keep]


def _farthest_points(points: np.ndarray, count: int) -> np.ndarray:
    """Indices into ``points`` of a deterministic farthest-point sample (starting at the lowest index)."""
    count = min(int(count), len(points))
    pick = [0]
    d = np.linalg.norm(points - points[0], axis=1)
    for _ in range(count - 1):
        i = int(np.argmax(d))
        pick.append(i)
        d = np.minimum(d, np.linalg.norm(points - points[i], axis=1))
    return np.asarray(pick)


def _node_normals(scene: Scene) -> np.ndarray:
    """(N, 3) area-weighted outward normals of the tet mesh's boundary at its nodes (0 inside)."""
    from sim.mesh import boundary_faces

    x = scene.mesh.nodes
    f = boundary_faces(scene.mesh.tets)
    n = np.cross(x[f[:, 1]] - x[f[:, 0]], x[f[:, 2]] - x[f[:, 0]])
    out = np.zeros_like(x)
    for k in range(3):
        np.add.at(out, f[:, k], n)
    return out / np.maximum(np.linalg.norm(out, axis=1, keepdims=True), 1e-30)


# ---------------------------------------------------------------------------------------------------- selector
