"""The three scenes (patch, liver, triangulation) and scenes from user meshes.

A ``Scene`` bundles the model with what a task needs to address the tissue: the display surface
(embedded in the tets), grasp candidates, gripper start points and the workspace. All in SI units;
frames are documented in ``assets/generate.py`` and README.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from assets import generate as gen
from sim.builder import DEFAULT_COLOURING, Attachments, Grasp, build_model
from sim.io import load_mesh
from sim.mesh import TetMesh, barycentric, boundary_faces, surface_nodes
from sim.types import Model

SCENE_NAMES = ("patch", "liver", "triangulation")
ASSET_DIR = gen.ASSET_DIR


@dataclass
class Material:
    youngs_modulus: float  # Pa
    poisson_ratio: float
    density: float  # kg/m^3
    damping: float = 10.0  # 1/s


@dataclass
class Scene:
    """A tissue scene: mesh, constraints, grippers and display surface. Build its model with ``build``."""

    name: str
    mesh: TetMesh
    material: Material
    fixed: np.ndarray  # (F,) int clamped nodes
    gripper_points: np.ndarray  # (G, 3) m, grasp points (nearest surface nodes are grasped)
    grasp_radius: float  # m: surface nodes this close to a grasp point are grasped with it
    workspace: tuple[np.ndarray, np.ndarray]  # (lo (3,), hi (3,)) m: box the grippers stay in
    planar: bool  # grippers move in the xy plane only
    support_height: float = -np.inf  # m
    support_friction: float = 0.0
    gravity: tuple[float, float, float] = (0.0, 0.0, -9.81)
    tet_stiffness_scale: np.ndarray | None = None  # (T,)
    attachments: Attachments = field(default_factory=Attachments)
    surface_vertices: np.ndarray = field(default=None)  # (V, 3) m display surface at rest
    surface_faces: np.ndarray = field(default=None)  # (S, 3)
    anchor_points: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))  # (a, 3) m, drawn as anchors
    tissue_nodes: np.ndarray | None = None  # (n,) nodes of the manipulated body (liver, not bed); None: all
    # m: the strain safety limit applies to tissue tets whose centre is at least this far from every grasped
    # and clamped node. Next to a point grasp or clamp the strain of linear tets is a singularity that grows
    # without bound as the mesh is refined; 20 mm from them it is stable under refinement (liver, 18 / 12 mm
    # grids: 0.445 / 0.448 at the same goal).
    strain_exclusion_radius: float = 0.02
    # Gauss-Seidel colouring of tets and attachments (sim.mesh.COLOURINGS): the order of the projections
    colouring: str = DEFAULT_COLOURING
    # at most this many tets and attachments per colour (None: no cap; the fused GPU solver's lanes per world)
    max_colour_size: int | None = None

    def __post_init__(self) -> None:
        if self.surface_vertices is None:
            self.surface_vertices = self.mesh.surface_vertices
            self.surface_faces = self.mesh.surface_faces
        if self.surface_vertices is None:
            faces = boundary_faces(self.mesh.tets)
            used, inv = np.unique(faces, return_inverse=True)
            self.surface_vertices = self.mesh.nodes[used]
            self.surface_faces = inv.reshape(faces.shape)
        self._surface_nodes = surface_nodes(self.mesh.tets)

    # ------------------------------------------------------------------ grasps
    def grasped_nodes(self, point: np.ndarray) -> np.ndarray:
        """Surface nodes grasped by a gripper at ``point`` (m): those within ``grasp_radius``, at least the nearest."""
        cand = np.setdiff1d(self._surface_nodes, self.fixed)
        if self.tissue_nodes is not None:  # grippers hold the liver, not the bed under it
            cand = np.intersect1d(cand, self.tissue_nodes)
        d = np.linalg.norm(self.mesh.nodes[cand] - point, axis=1)
        sel = cand[d <= self.grasp_radius]
        return sel if len(sel) else cand[[int(np.argmin(d))]]

    def distance_to_tissue(self, point: np.ndarray) -> float:
        """m from ``point`` to the nearest surface node."""
        return float(np.linalg.norm(self.mesh.nodes[self._surface_nodes] - point, axis=1).min())

    def with_grippers(self, points: np.ndarray) -> Scene:
        """A copy whose grippers grasp at ``points`` (G, 3) m."""
        return dataclasses.replace(self, gripper_points=np.asarray(points, float).reshape(-1, 3))

    def with_material(self, **kw) -> Scene:
        return dataclasses.replace(self, material=dataclasses.replace(self.material, **kw))

    # ------------------------------------------------------------------ model
    def build(self, device: str = "cpu", gravity: bool = True) -> Model:
        """The simulation model of this scene with its material, clamps, grasps and attachments."""
        grasps = []
        taken: set[int] = set()
        for p in self.gripper_points:
            nodes = np.array([n for n in self.grasped_nodes(p) if n not in taken], int)
            taken |= set(nodes.tolist())
            grasps.append(Grasp(nodes=nodes, position=np.asarray(p, float)))
        m = self.material
        monitored = self.strain_monitored_tets(np.concatenate([g.nodes for g in grasps] + [self.fixed]))
        return build_model(
            self.mesh.nodes, self.mesh.tets,
            youngs_modulus=m.youngs_modulus, poisson_ratio=m.poisson_ratio, density=m.density,
            damping=m.damping, fixed=self.fixed, grasps=grasps, attachments=self.attachments,
            tet_stiffness_scale=self.tet_stiffness_scale, strain_monitored=monitored,
            gravity=self.gravity if gravity else (0.0, 0.0, 0.0),
            support_height=self.support_height, support_friction=self.support_friction, colouring=self.colouring,
            max_colour_size=self.max_colour_size, device=device,
        )  # fmt: skip

    def strain_monitored_tets(self, held_nodes: np.ndarray) -> np.ndarray:
        """(T,) bool in mesh order: tissue tets at least ``strain_exclusion_radius`` from ``held_nodes``
        (grasped and clamped); all tissue tets if that leaves none."""
        tets = self.mesh.tets
        tissue = np.ones(len(tets), bool) if self.tissue_nodes is None else np.all(np.isin(tets, self.tissue_nodes), 1)
        held = self.mesh.nodes[np.unique(np.asarray(held_nodes, int))]
        if len(held) == 0:
            return tissue
        centres = self.mesh.nodes[tets].mean(axis=1)
        d = np.min(np.linalg.norm(centres[:, None, :] - held[None], axis=-1), axis=1)
        far = tissue & (d >= self.strain_exclusion_radius)
        return far if far.any() else tissue

    def embed(self, points: np.ndarray, model: Model) -> tuple[np.ndarray, np.ndarray]:
        """Embed material points (P, 3) m at rest in ``model``'s tets: (tet (P,), weights (P, 4)).

        Only tets of the manipulated body (all of whose nodes are in ``tissue_nodes``) are used, so
        points on the liver's back embed in the liver, not in the bed under it. ``tet`` indexes
        ``model.tets_np`` (which is in colour order, not the mesh's order).
        """
        points = np.asarray(points, float).reshape(-1, 3)
        if self.tissue_nodes is None:
            return barycentric(points, model.rest_positions_np, model.tets_np)
        eligible = np.where(np.all(np.isin(model.tets_np, self.tissue_nodes), axis=1))[0]
        tet, w = barycentric(points, model.rest_positions_np, model.tets_np[eligible])
        return eligible[tet], w


# ---------------------------------------------------------------------------------------------------


def _corner_nodes(nodes: np.ndarray, corners: np.ndarray, radius: float) -> np.ndarray:
    out = [np.where(np.linalg.norm(nodes - c, axis=1) <= radius)[0] for c in corners]
    return np.unique(np.concatenate(out))


def patch_scene() -> Scene:
    """10 cm x 10 cm x 3 mm patch on a frictionless support, clamped at its four corners.

    Frame: mid-surface in the xy plane centred at the origin, corners at (+-0.05, +-0.05, 0).
    One gripper at the middle of the +x edge by default; grippers move in-plane.
    """
    mesh = _load_asset("patch.msh")
    h = gen.PATCH_SIZE / 2
    corners = np.array([[sx * h, sy * h, 0.0] for sx in (-1, 1) for sy in (-1, 1)])
    fixed = _corner_nodes(mesh.nodes, corners, radius=gen.PATCH_THICKNESS)
    return Scene(
        name="patch",
        mesh=mesh,
        material=Material(youngs_modulus=20e3, poisson_ratio=0.45, density=1070.0, damping=20.0),
        fixed=fixed,
        gripper_points=np.array([[h, 0.0, 0.0]]),
        grasp_radius=0.011,  # a 20 x 10 mm jaw: 8 nodes of the 1 cm grid
        workspace=(np.array([-0.08, -0.08, -0.01]), np.array([0.08, 0.08, 0.01])),
        planar=True,
        support_height=-gen.PATCH_THICKNESS / 2,
        support_friction=0.0,
        anchor_points=corners,
    )


def _liver_parts() -> tuple[TetMesh, np.ndarray, Attachments, np.ndarray]:
    """Liver on its fascia bed as one mesh: nodes, tets, attachments (liver back to bed top) and
    per-tet stiffness (bed softer)."""
    liver = _load_asset("liver.msh")
    bed = _load_asset("liver_bed.msh")
    surface = _load_surface("liver_surface.obj")
    n_liver = len(liver.nodes)
    nodes = np.concatenate([liver.nodes, bed.nodes])
    tets = np.concatenate([liver.tets, bed.tets + n_liver])
    scale = np.concatenate([np.ones(len(liver.tets)), np.full(len(bed.tets), 0.5)])
    # liver nodes on its back face are tied to the material point of the bed just below (eq. 6)
    back = np.where(np.abs(liver.nodes[:, 2] - gen.BED_THICKNESS) < 1e-6)[0]
    t_b, w_b = barycentric(liver.nodes[back], bed.nodes, bed.tets)
    att = Attachments(
        nodes_a=np.repeat(back[:, None], 4, axis=1),
        weights_a=np.tile([1.0, 0.0, 0.0, 0.0], (len(back), 1)),
        nodes_b=bed.tets[t_b] + n_liver,
        weights_b=w_b,
    )
    mesh = TetMesh(nodes, tets, np.asarray(surface.vertices), np.asarray(surface.faces))
    return mesh, np.arange(n_liver, len(nodes)), att, scale


def _on_display_surface(mesh: TetMesh, points: np.ndarray) -> np.ndarray:
    """(G, 3) m: the display-surface vertex nearest to each of ``points`` (G, 3), so that a gripper
    is drawn touching the tissue the user sees."""
    d = np.linalg.norm(mesh.surface_vertices[None] - np.asarray(points, float)[:, None], axis=2)
    return mesh.surface_vertices[np.argmin(d, axis=1)]


def liver_scene() -> Scene:
    """Liver (about 25 x 15 x 8 cm, E 5 kPa, nu 0.45, 1060 kg/m^3) on an 8 mm fascia bed on the support z = 0.

    Frame: bounding box centred on x = y = 0, longest axis x, back at z = 8 mm on the bed, whose
    underside rests on the support plane z = 0 (friction 0.3). The liver's back nodes are tied to the
    bed by soft-soft attachments (eq. 6); the bed (half as stiff) has its rim clamped to the body wall.
    Clamped at one corner (nodes within 25 mm of the tip of the left lobe, +x). One gripper on the
    right lobe's anterior side by default, on the display surface.
    """
    mesh, bed_nodes, att, scale = _liver_parts()
    nodes = mesh.nodes
    ex, ey = gen.BED_HALF_EXTENT
    bed_xy = nodes[bed_nodes, :2]
    rim = bed_nodes[(np.abs(bed_xy[:, 0]) > ex - 1e-6) | (np.abs(bed_xy[:, 1]) > ey - 1e-6)]
    liver_nodes = np.setdiff1d(np.arange(len(nodes)), bed_nodes)
    corner = nodes[liver_nodes[np.argmax(nodes[liver_nodes, 0] - 0.3 * nodes[liver_nodes, 1])]]
    clamp = liver_nodes[np.linalg.norm(nodes[liver_nodes] - corner, axis=1) <= 0.025]
    return Scene(
        name="liver",
        mesh=mesh,
        material=Material(youngs_modulus=5e3, poisson_ratio=0.45, density=1060.0, damping=10.0),
        fixed=np.concatenate([rim, clamp]),
        gripper_points=_on_display_surface(mesh, [[-0.06, -0.06, 0.04]]),
        grasp_radius=0.03,  # a jaw holding 13 nodes of the 18 mm grid
        workspace=(np.array([-0.2, -0.15, 0.0]), np.array([0.2, 0.15, 0.2])),
        planar=False,
        support_height=0.0,
        support_friction=0.3,
        tet_stiffness_scale=scale,
        attachments=att,
        anchor_points=corner[None],
        tissue_nodes=liver_nodes,
    )


def triangulation_scene() -> Scene:
    """The liver with one fixed anchor point on its upper surface and two grippers (paper Fig. 5)."""
    base = liver_scene()
    nodes = base.mesh.nodes
    n_bed = len(_load_asset("liver_bed.msh").nodes)
    liver_nodes = np.arange(len(nodes) - n_bed)
    anchor_point = np.array([0.03, 0.0, 0.07])
    anchor = liver_nodes[np.argmin(np.linalg.norm(nodes[liver_nodes] - anchor_point, axis=1))]
    bed_rim = base.fixed[base.fixed >= len(liver_nodes)]
    return dataclasses.replace(
        base,
        name="triangulation",
        fixed=np.concatenate([bed_rim, [anchor]]),
        gripper_points=_on_display_surface(base.mesh, [[-0.07, -0.05, 0.05], [-0.07, 0.05, 0.05]]),
        anchor_points=nodes[[anchor]],
    )


def mesh_scene(path: str | Path) -> Scene:
    """A scene from a user mesh: clamped at its lowest nodes, one gripper at its highest node."""
    mesh = load_mesh(path)
    nodes = mesh.nodes
    zmin = nodes[:, 2].min()
    extent = np.ptp(nodes, axis=0)
    fixed = np.where(nodes[:, 2] <= zmin + 0.05 * extent[2] + 1e-9)[0]
    top = nodes[np.argmax(nodes[:, 2])]
    lo, hi = nodes.min(axis=0) - extent, nodes.max(axis=0) + extent
    return Scene(
        name=Path(path).stem,
        mesh=mesh,
        material=Material(youngs_modulus=5e3, poisson_ratio=0.45, density=1060.0, damping=10.0),
        fixed=fixed,
        gripper_points=top[None],
        grasp_radius=0.05 * float(extent.max()),
        workspace=(lo, hi),
        planar=False,
    )


def make_scene(name_or_path: str) -> Scene:
    """A scene by name (``patch``, ``liver``, ``triangulation``) or from a mesh file path."""
    if name_or_path in SCENE_NAMES:
        return {"patch": patch_scene, "liver": liver_scene, "triangulation": triangulation_scene}[name_or_path]()
    p = Path(name_or_path)
    if p.suffix:
        return mesh_scene(p)
    raise ValueError(f"scene {name_or_path!r} is not one of {SCENE_NAMES} nor a mesh path (.obj/.stl/.ply/.msh/.vtk)")


def _load_asset(name: str) -> TetMesh:
    return load_mesh(ASSET_DIR / name)


def _load_surface(name: str):
    import trimesh

    return trimesh.load(ASSET_DIR / name, process=False, force="mesh")
