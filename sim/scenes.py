"""The three scenes (patch, liver, triangulation) and scenes from user meshes.

A ``Scene`` bundles the model with what a task needs to address the tissue: the display surface
(embedded in the tets), grasp candidates, gripper start points and the workspace. All in SI units;
frames and sizes are in ``sim/dimensions.py`` and README; the procedural meshes come from ``sim/geometry.py``.
"""

from __future__ import annotations

import dataclasses
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from sim import dimensions as dim
from sim import geometry
from sim.builder import DEFAULT_COLOURING, Attachments, Grasp, build_model
from sim.io import load_mesh
from sim.mesh import TetMesh, barycentric, boundary_faces, grid_tet_mesh, surface_nodes
from sim.types import Model

# the shipped scenes; ``liver`` is the CPU default (an interactive MPPI iteration on 2 cores), ``liver-fine`` the
# CUDA default (``default_scene``); any resolution is ``liver@<mm>mm``
SCENE_NAMES = ("patch", "liver", "liver-fine", "triangulation", "triangulation-fine")
ASSET_DIR = geometry.ASSET_DIR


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
    # (docs/experiments/jaw_strain.md: the liver's 16, 10 and 7 mm grids)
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


# ---------------------------------------------------------------------------------------------------


def _corner_nodes(nodes: np.ndarray, corners: np.ndarray, radius: float) -> np.ndarray:
    out = [np.where(np.linalg.norm(nodes - c, axis=1) <= radius)[0] for c in corners]
    return np.unique(np.concatenate(out))


def patch_scene() -> Scene:
    """10 cm x 10 cm x 3 mm patch on a frictionless support, clamped at its four corners. ``make_scene("patch")``
    builds it from its description, assets/patch.toml (tests/test_scene_descriptions.py: the same model).

    Frame: mid-surface in the xy plane centred at the origin, corners at (+-0.05, +-0.05, 0).
    One gripper at the middle of the +x edge by default; grippers move in-plane.
    """
    mesh = _load_asset("patch.msh")
    h = dim.PATCH_SIZE / 2
    corners = np.array([[sx * h, sy * h, 0.0] for sx in (-1, 1) for sy in (-1, 1)])
    fixed = _corner_nodes(mesh.nodes, corners, radius=dim.PATCH_THICKNESS)
    return Scene(
        name="patch",
        mesh=mesh,
        material=Material(youngs_modulus=20e3, poisson_ratio=0.45, density=1070.0, damping=20.0),
        fixed=fixed,
        gripper_points=np.array([[h, 0.0, 0.0]]),
        grasp_radius=0.011,  # a 20 x 10 mm jaw: 8 nodes of the 1 cm grid
        workspace=(np.array([-0.08, -0.08, -0.01]), np.array([0.08, 0.08, 0.01])),
        planar=True,
        support_height=-dim.PATCH_THICKNESS / 2,
        support_friction=0.0,
        anchor_points=corners,
    )


def _liver_mesh(cell: float) -> tuple[np.ndarray, np.ndarray]:
    """The liver's tet grid at ``cell`` (m) in the scene frame: nodes (N, 3) m, tets (T, 4)."""
    nodes, tets = geometry.liver_tet_mesh(cell)
    return nodes + np.asarray(dim.LIVER_LOCAL_TO_SCENE), tets


def _ligament(liver_nodes: np.ndarray, cell: float) -> tuple[np.ndarray, ...]:
    """The coronary ligament: a strip of diaphragm-like tissue under the liver's posterior band, its outer edge
    clamped, and the band's lower-surface nodes tied to it (eq. 6).

    Returns strip nodes (S, 3) m, strip tets (St, 4), the tied liver nodes (A,), the strip tets holding their
    material points (A,) and barycentric weights (A, 4), and the strip's clamped nodes (indices into the strip).
    """
    shift = np.asarray(dim.LIVER_LOCAL_TO_SCENE)
    x0, x1 = dim.LIGAMENT_X_RANGE

    def edge(x: np.ndarray) -> np.ndarray:  # posterior edge y (scene frame) at scene x
        return geometry.posterior_edge_y(np.asarray(x) - shift[0]) + shift[1]

    ys = edge(np.linspace(x0, x1, 200))
    y_lo = ys.min() - dim.LIGAMENT_BAND
    y_hi = ys.max() + dim.LIGAMENT_OVERHANG

    def keep(c: np.ndarray) -> np.ndarray:  # strip cells from the band's inner side to the overhang
        e = edge(c[:, 0])
        return (c[:, 1] >= e - dim.LIGAMENT_BAND) & (c[:, 1] <= e + dim.LIGAMENT_OVERHANG)

    nx = max(1, int(round((x1 - x0) / cell)))
    ny = max(1, int(round((y_hi - y_lo) / cell)))
    strip_nodes, strip_tets = grid_tet_mesh((nx, ny, 1), [x0, y_lo, 0.0], [x1, y_hi, dim.LIGAMENT_THICKNESS],
                                            keep_cell=keep)  # fmt: skip
    # liver nodes of the lower surface in the band, inside the strip's footprint
    e = edge(liver_nodes[:, 0])
    band = np.where((np.abs(liver_nodes[:, 2]) < 1e-9) & (liver_nodes[:, 1] >= e - dim.LIGAMENT_BAND)
                    & (liver_nodes[:, 0] >= x0) & (liver_nodes[:, 0] <= x1))[0]  # fmt: skip
    tet, w = barycentric(liver_nodes[band], strip_nodes, strip_tets)
    inside = w.min(axis=1) > -1e-6
    band, tet, w = band[inside], tet[inside], w[inside]
    # the strip's outer edge is held by the body wall: its nodes beyond the overhang's last cell
    outer = strip_nodes[:, 1] >= edge(strip_nodes[:, 0]) + dim.LIGAMENT_OVERHANG - 0.5 * cell
    ends = (strip_nodes[:, 0] <= x0 + 1e-9) | (strip_nodes[:, 0] >= x1 - 1e-9)
    clamped = np.where(outer | (ends & (strip_nodes[:, 1] >= edge(strip_nodes[:, 0]))))[0]
    return strip_nodes, strip_tets, band, tet, w, clamped


def _liver_parts(cell: float) -> tuple[TetMesh, np.ndarray, Attachments, np.ndarray, np.ndarray]:
    """Liver and its ligament strip as one mesh: mesh (display surface embedded), the strip's node indices,
    the attachments (band to strip, eq. 6), per-tet stiffness scale and the strip's clamped nodes."""
    liver_nodes, liver_tets = _liver_mesh(cell)
    strip_nodes, strip_tets, band, tet, w, strip_clamped = _ligament(liver_nodes, cell)
    n = len(liver_nodes)
    nodes = np.concatenate([liver_nodes, strip_nodes])
    tets = np.concatenate([liver_tets, strip_tets + n])
    scale = np.concatenate([np.ones(len(liver_tets)), np.full(len(strip_tets), dim.LIGAMENT_STIFFNESS_SCALE)])
    att = Attachments(
        nodes_a=np.repeat(band[:, None], 4, axis=1),
        weights_a=np.tile([1.0, 0.0, 0.0, 0.0], (len(band), 1)),
        nodes_b=strip_tets[tet] + n,
        weights_b=w,
    )
    surface = _load_surface("liver_surface.obj")
    mesh = TetMesh(nodes, tets, np.asarray(surface.vertices), np.asarray(surface.faces))
    return mesh, np.arange(n, len(nodes)), att, scale, strip_clamped + n


def _on_display_surface(mesh: TetMesh, points: np.ndarray) -> np.ndarray:
    """(G, 3) m: the display-surface vertex nearest to each of ``points`` (G, 3), so that a gripper
    is drawn touching the tissue the user sees."""
    d = np.linalg.norm(mesh.surface_vertices[None] - np.asarray(points, float)[:, None], axis=2)
    return mesh.surface_vertices[np.argmin(d, axis=1)]


def liver_scene(cell: float = dim.LIVER_CELL, name: str = "liver") -> Scene:
    """Liver (about 25 x 15 x 8 cm, E 5 kPa, nu 0.45, 1060 kg/m^3) resting on the support z = 0, held as anatomy
    holds it: clamped at the left lobe's tip (the paper's corner; the left triangular ligament) and tied (eq. 6)
    along the posterior band of its lower surface to a ligament strip (coronary ligament / bare area) whose outer
    edge is clamped. Everything else rests on the support (friction 0.3), free to lift and retract.

    ``cell``: tet grid spacing (m). Frame: ``sim.dimensions``. One gripper on the right lobe's anterior side.
    """
    mesh, strip, att, scale, strip_clamped = _liver_parts(cell)
    nodes = mesh.nodes
    liver_nodes = np.setdiff1d(np.arange(len(nodes)), strip)
    corner = nodes[liver_nodes[np.argmax(nodes[liver_nodes, 0] - 0.3 * nodes[liver_nodes, 1])]]
    clamp = liver_nodes[np.linalg.norm(nodes[liver_nodes] - corner, axis=1) <= dim.LIVER_CLAMP_RADIUS]
    return Scene(
        name=name,
        mesh=mesh,
        material=Material(youngs_modulus=dim.LIVER_YOUNGS_MODULUS, poisson_ratio=0.45, density=1060.0, damping=10.0),
        fixed=np.concatenate([strip_clamped, clamp]),
        gripper_points=_on_display_surface(mesh, [[-0.06, -0.06, 0.04]]),
        grasp_radius=dim.LIVER_GRASP_RADIUS,
        workspace=(np.array([-0.2, -0.15, 0.0]), np.array([0.2, 0.2, 0.2])),
        planar=False,
        support_height=0.0,
        support_friction=0.3,
        tet_stiffness_scale=scale,
        attachments=att,
        anchor_points=corner[None],
        tissue_nodes=liver_nodes,
        cell=cell,
    )


def triangulation_scene(cell: float = dim.LIVER_CELL, name: str = "triangulation") -> Scene:
    """The liver with one fixed anchor point on its upper surface and two grippers (paper Fig. 5)."""
    base = liver_scene(cell)
    nodes = base.mesh.nodes
    liver_nodes = base.tissue_nodes
    anchor_point = np.asarray(dim.TRIANGULATION_ANCHOR)
    anchor = liver_nodes[np.argmin(np.linalg.norm(nodes[liver_nodes] - anchor_point, axis=1))]
    strip_clamped = base.fixed[~np.isin(base.fixed, liver_nodes)]
    return dataclasses.replace(
        base,
        name=name,
        fixed=np.concatenate([strip_clamped, [anchor]]),
        gripper_points=_on_display_surface(base.mesh, dim.TRIANGULATION_GRIPPERS),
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


FINE_VARIANTS = {"liver": "liver-fine", "triangulation": "triangulation-fine"}


def fine_variant(name: str) -> str:
    """The shipped scene ``name`` on its fine mesh (``liver`` -> ``liver-fine``); other names as they are."""
    return FINE_VARIANTS.get(name, name)


def default_scene(device: str) -> str:
    """The liver the app and the experiment open by default on ``device``: the fine mesh on CUDA (at least 6,000
    liver tets), the coarse one on the CPU (an interactive MPPI iteration on 2 cores)."""
    return "liver-fine" if str(device).startswith("cuda") else "liver"


def _liver_family(base: str, cell: float, name: str) -> Scene:
    return {"liver": liver_scene, "triangulation": triangulation_scene}[base](cell, name=name)


def make_scene(name_or_path: str) -> Scene:
    """A scene by name (``SCENE_NAMES``), a liver scene at another resolution (``liver@12mm``,
    ``triangulation@8mm``: the tet grid spacing in mm, 3 to 50), or from a mesh file path."""
    if name_or_path == "patch":  # described with the [mesh] keys (assets/patch.toml): the same model as patch_scene()
        from sim.mesh_scene import scene_from_description

        return scene_from_description(ASSET_DIR / "patch.toml")
    for base in ("liver", "triangulation"):
        if name_or_path == base:
            return _liver_family(base, dim.LIVER_CELL, base)
        if name_or_path == f"{base}-fine":
            return _liver_family(base, dim.LIVER_FINE_CELL, name_or_path)
        m = re.fullmatch(rf"{base}@([0-9]*\.?[0-9]+)mm", name_or_path)
        if m:
            cell_mm = float(m.group(1))
            if not 3.0 <= cell_mm <= 50.0:
                raise ValueError(f"scene {name_or_path!r}: grid spacing {cell_mm:g} mm is out of range (3 to 50 mm)")
            return _liver_family(base, cell_mm * 1e-3, name_or_path)
    p = Path(name_or_path)
    if p.suffix:
        return mesh_scene(p)
    raise ValueError(f"scene {name_or_path!r} is not one of {', '.join(SCENE_NAMES)}, a resolution such as "
                     f"'liver@12mm', nor a mesh path (.obj/.stl/.ply/.msh/.vtk/.vtu)")  # fmt: skip


def _load_asset(name: str) -> TetMesh:
    return load_mesh(ASSET_DIR / name)


def _load_surface(name: str):
    import trimesh

    return trimesh.load(ASSET_DIR / name, process=False, force="mesh")
