"""A scene from a [mesh] description: regions, fixed nodes, ties to a strip, the support, the settle check; the
kidney scenario (a y-up centimetre mesh that is not ours, new keys only) settles under its limits and reaches its
15 mm goal on the CPU."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from control.runner import build_scenario, run_scenario, scenario_setup
from control.scenario import ScenarioError, load_scenario, parse_scenario
from sim.mesh_scene import build_mesh_scene
from sim.mesh_spec import MeshSpecError, parse_mesh_spec


@pytest.fixture(scope="module")
def slab(tmp_path_factory):
    """A 12 x 8 x 3 cm box surface written in mm, z up."""
    path = tmp_path_factory.mktemp("mesh") / "slab.stl"
    trimesh.creation.box([120.0, 80.0, 30.0]).export(path)
    return path


def _spec(slab, **kw):
    return parse_mesh_spec({"file": str(slab), "unit": "mm", "resolution_mm": 10, **kw})


def test_regions_fixed_ties_and_support(slab):
    s = build_mesh_scene(_spec(slab, youngs_modulus=8000.0, fixed=[{"box_mm": [-60, -40, 0, -50, 40, 30]}],
                               regions=[{"sphere_mm": [30, 0, 15, 12], "stiffness_factor": 5.0}],
                               ties=[{"highest_mm": 0.5, "thickness_mm": 4, "overhang_mm": 10}],
                               support={"friction": 0.2}))  # fmt: skip
    x = s.mesh.nodes
    tissue = s.tissue_nodes
    assert len(tissue) < len(x)  # a strip was added after the slab's nodes
    t = x[tissue]
    np.testing.assert_allclose(t.min(axis=0), [-0.06, -0.04, 0.0], atol=1e-9)  # centred, on z = 0
    fixed_tissue = np.intersect1d(s.fixed, tissue)
    assert np.all(x[fixed_tissue, 0] <= -0.05 + 1e-9) and len(fixed_tissue) == 2 * 9 * 4  # two layers of 9 x 4
    stiff = s.tet_stiffness_scale[: np.all(np.isin(s.mesh.tets, tissue), axis=1).sum()]
    assert set(np.unique(stiff)) == {1.0, 5.0}
    a = s.attachments
    assert len(a) == 13 * 9  # every node of the upper face is tied
    pa = np.einsum("ak,aki->ai", a.weights_a, x[a.nodes_a])
    pb = np.einsum("ak,aki->ai", a.weights_b, x[a.nodes_b])
    np.testing.assert_allclose(pa, pb, atol=1e-12)  # coincide at rest (eq. 6)
    strip = np.setdiff1d(np.arange(len(x)), tissue)
    rim = np.intersect1d(s.fixed, strip)
    assert len(rim) > 0 and np.all(np.isin(a.nodes_b, strip))
    assert np.all(np.abs(x[rim, :2]).max(axis=1) >= 0.05 - 1e-9)  # the strip is clamped at its rim only
    assert s.support_height == 0.0 and s.support_friction == 0.2
    model = s.build()  # and it builds
    assert model.num_nodes == len(x)


@pytest.mark.parametrize(
    "table, match",
    [
        ({"unit": "furlong"}, r"mesh.unit = 'furlong' is not a unit: use m, cm, mm or a number"),
        ({"up": "w"}, r"mesh.up = 'w' is not an axis: use one of x, y, z, -x, -y, -z"),
        ({"colour": 1}, r"unknown key mesh.'colour'; allowed in \[mesh\]: file"),
        ({"fixed": [{"box_mm": [0, 0, 0]}]}, r"mesh.fixed\[0\].box_mm must be a list of 6 finite numbers"),
        ({"fixed": [{"lowest_mm": 5, "nodes": [1]}]}, r"mesh.fixed\[0\] needs exactly one of box_mm.*it has 2"),
        (
            {"fixed": [{"sphere_mm": [500, 0, 0, 5]}]},
            r"mesh.fixed\[0\] \(sphere_mm = \[500.0, 0.0, 0.0, 5.0\]\) selects no node of the mesh; the mesh spans "
            r"x in \[-60.0, 60.0\]",
        ),
        ({"fixed": [{"nodes": [10**6]}]}, r"mesh.fixed\[0\]: node 1000000 does not exist"),
        ({"regions": [{"lowest_mm": 5}]}, r"mesh.regions\[0\] needs exactly one of youngs_modulus"),
        ({"poisson_ratio": 0.5}, r"mesh.poisson_ratio = 0.5 is out of range: must be in \(0, 0.49\]"),
        ({"resolution_mm": 0.1}, r"mesh.resolution_mm = 0.1 is out of range"),
        ({"support": {"height": 0}}, r"unknown key mesh.support.'height'; allowed: enabled, height_mm, friction"),
    ],
)
def test_bad_mesh_sections_are_refused(slab, table, match):
    with pytest.raises(MeshSpecError, match=match):
        build_mesh_scene(_spec(slab, **table))


def test_scenario_mesh_section_and_refusals(slab):
    data = {"mesh": {"file": str(slab), "unit": "mm", "fixed": [{"lowest_mm": 3}]},
            "grippers": [{"point_mm": [60, 0, 30]}],
            "targets": [{"point": [0.055, 0.0, 0.028], "goal_offset_mm": [0, 0, 5]}]}  # fmt: skip
    sc = parse_scenario(data)
    assert sc.scene == "slab" and sc.mesh is not None
    np.testing.assert_allclose(sc.grippers, [[0.06, 0.0, 0.03]])
    setup = scenario_setup(sc)
    assert setup.scene.source is sc.mesh
    with pytest.raises(ScenarioError, match="give either scene = ... or a \\[mesh\\] section, not both"):
        parse_scenario({**data, "scene": "patch"})
    with pytest.raises(ScenarioError, match=r"mesh.up = 'q' is not an axis"):
        parse_scenario({**data, "mesh": {**data["mesh"], "up": "q"}})


def test_settle_check_names_where_and_what_to_fix(slab):
    """A soft slab hung from a small clamp at one end, no support under it: it starts over its strain limit; the
    check says so, names the clamp, and suggests a support or a tie instead of starting."""
    data = {"mesh": {"file": str(slab), "unit": "mm", "youngs_modulus": 2000.0, "support": {"enabled": False},
                     "fixed": [{"box_mm": [-60, -10, 0, -55, 10, 30]}]},
            "grippers": [{"point_mm": [60, 0, 30]}],
            "targets": [{"point": [0.055, 0.0, 0.028], "goal_offset_mm": [0, 0, 5]}]}  # fmt: skip
    with pytest.raises(ScenarioError, match=r"starts over its limits after settling under gravity: .*strain [0-9.]+ > "
                                            r"limit 0.2 at \[.*\] mm, \d+ mm from mesh.fixed\[0\] \(box_mm = .*\): "
                                            r"the tissue hangs from it.*\[mesh.support\]"):  # fmt: skip
        build_scenario(parse_scenario(data))


@pytest.mark.slow
def test_kidney_scenario_settles_and_reaches_its_goal():
    """The shipped kidney (assets/kidney_cm_yup.obj: y up, centimetres; control/scenarios/kidney.toml with the
    [mesh] keys only) starts within its limits and reaches its 15 mm goal on the CPU."""
    sc = load_scenario("kidney")
    assert sc.mesh is not None and sc.mesh.unit == 0.01 and sc.mesh.up == "y"
    r = run_scenario(sc)
    assert r.initial_error_mm[0] == pytest.approx(15.0, abs=0.5)
    assert r.success, r.message
    assert r.final_error_mm[0] <= 2.5
    assert r.peak_strain <= r.strain_limit and r.peak_gripper_force_n <= r.force_limit_n
