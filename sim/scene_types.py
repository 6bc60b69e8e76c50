"""The scene types: ``Material`` (the tissue's constants) and ``Scene`` (a model's mesh, constraints, grippers and
display surface). Their own module so that the builders of scenes (``sim.scenes``, ``sim.mesh_scene``) import them
without importing each other. SI units."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np

from sim.builder import DEFAULT_COLOURING, Attachments, Grasp, build_model
from sim.mesh import TetMesh, barycentric, boundary_faces, surface_nodes
from sim.types import Model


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
    # m: a jaw's hold region is the grasped tissue: the tissue tets with a grasped node or whose centre lies within
    # grasp_radius + hold_margin of the grasp point (the contact patch and one ring of the fine grid). Its strain is
    # the jaw strain (a volume mean: next to a rigid grasp the tets' own strain is singular and grows as the mesh is
    # refined, the mean over a region of fixed size converges); every other tissue tet counts in the tissue strain
    # (docs/strain.md: the liver's 16, 10 and 7 mm grids)
    hold_margin: float = 0.01
    # Gauss-Seidel colouring of tets and attachments (sim.mesh.COLOURINGS): the order of the projections
    colouring: str = DEFAULT_COLOURING
    # at most this many tets and attachments per colour (None: no cap; the fused GPU solver's lanes per world)
    max_colour_size: int | None = None
    cell: float | None = None  # m: tet grid spacing of a procedural scene (None: a mesh file's)
    source: object | None = None  # the sim.mesh_spec.MeshSpec a [mesh] scene was built from (None: another scene)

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
        # the nodes a gripper may hold (once per scene: grasp selection asks for hundreds of points); grippers hold
        # the liver, not the ligament strip under it
        self._graspable = np.setdiff1d(self._surface_nodes, self.fixed)
        if self.tissue_nodes is not None:
            self._graspable = np.intersect1d(self._graspable, self.tissue_nodes)

    # ------------------------------------------------------------------ grasps
    @property
    def graspable_nodes(self) -> np.ndarray:
        """(K,) int, sorted: the nodes a gripper may hold (surface nodes of the tissue, not clamped)."""
        return self._graspable

    def grasped_nodes(self, point: np.ndarray) -> np.ndarray:
        """Surface nodes grasped by a gripper at ``point`` (m): those within ``grasp_radius``, at least the nearest."""
        cand = self._graspable
        d = np.linalg.norm(self.mesh.nodes[cand] - point, axis=1)
        sel = cand[d <= self.grasp_radius]
        return sel if len(sel) else cand[[int(np.argmin(d))]]

    def distance_to_tissue(self, point: np.ndarray) -> float:
        """m from ``point`` to the nearest surface node or display-surface vertex (a point the user sees on the
        tissue, where grasp selection's candidates lie, is on it)."""
        d_nodes = np.linalg.norm(self.mesh.nodes[self._surface_nodes] - point, axis=1).min()
        return float(min(d_nodes, np.linalg.norm(np.asarray(self.surface_vertices) - point, axis=1).min()))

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
        jaw = self.jaw_tets(np.array([g.position for g in grasps]).reshape(-1, 3), [g.nodes for g in grasps])
        return build_model(
            self.mesh.nodes, self.mesh.tets,
            youngs_modulus=m.youngs_modulus, poisson_ratio=m.poisson_ratio, density=m.density,
            damping=m.damping, fixed=self.fixed, grasps=grasps, attachments=self.attachments,
            tet_stiffness_scale=self.tet_stiffness_scale, strain_monitored=self.strain_monitored_tets(jaw), tet_jaw=jaw,
            gravity=self.gravity if gravity else (0.0, 0.0, 0.0),
            support_height=self.support_height, support_friction=self.support_friction, colouring=self.colouring,
            max_colour_size=self.max_colour_size, device=device,
        )  # fmt: skip

    @property
    def jaw_radius(self) -> float:
        """m: tissue tets whose centre lies this close to a grasp point belong to its jaw's hold region."""
        return self.grasp_radius + self.hold_margin

    def tissue_tets(self) -> np.ndarray:
        """(T,) bool in mesh order: the tets of the manipulated body (all of them unless ``tissue_nodes`` is set)."""
        tets = self.mesh.tets
        return np.ones(len(tets), bool) if self.tissue_nodes is None else np.all(np.isin(tets, self.tissue_nodes), 1)

    def jaw_tets(self, points: np.ndarray, grasped: list[np.ndarray], centres: np.ndarray | None = None,
                 tissue: np.ndarray | None = None) -> np.ndarray:  # fmt: skip
        """(T,) int in mesh order: the gripper whose hold region holds each tet, -1 for none. Gripper g's region:
        tissue tets with one of its ``grasped[g]`` nodes or with their centre within ``jaw_radius`` of ``points[g]``
        (G, 3) m; a tet in two regions belongs to the first. ``centres`` (T, 3) m and ``tissue`` (T,) bool may be
        given to save their computation (grasp selection asks for hundreds of grasp sets)."""
        tets = self.mesh.tets
        tissue = self.tissue_tets() if tissue is None else tissue
        centres = self.mesh.nodes[tets].mean(axis=1) if centres is None else centres
        out = np.full(len(tets), -1, int)
        for g, (p, nodes) in enumerate(zip(np.asarray(points, float).reshape(-1, 3), grasped, strict=True)):
            near = np.sum((centres - p) ** 2, axis=1) < self.jaw_radius**2
            if len(nodes):
                near |= np.any(np.isin(tets, np.asarray(nodes, int)), axis=1)
            out[near & tissue & (out < 0)] = g
        return out

    def strain_monitored_tets(self, jaw: np.ndarray) -> np.ndarray:
        """(T,) bool in mesh order: the tets the tissue strain limit applies to, every tissue tet outside the jaws'
        hold regions (``jaw`` (T,) from ``jaw_tets``) and without a clamped node (a clamp's first ring of
        elements: its own contact, where a clamp of one node, such as the triangulation's anchor, is a point
        load); all tissue tets if that leaves none."""
        tissue = self.tissue_tets()
        far = tissue & (np.asarray(jaw) < 0) & ~np.any(np.isin(self.mesh.tets, self.fixed), axis=1)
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
