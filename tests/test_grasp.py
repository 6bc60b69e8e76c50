"""Grasp-point selection: reachable candidates, scoring in replica copies, a goal only another grasp reaches, pairs."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import warp as wp

from control.grasp import GraspConfig, GraspScore, GraspSelector, candidate_points
from control.grasp_servo import grasp_nodes
from control.runner import build_scenario
from control.scenario import parse_scenario
from sim import make_scene
from sim.mesh import surface_nodes

# a target on the patch's +y half pulled 8 mm further +y: the preselected grasp on the +x edge can only shear it (in
# the closed loop MPPI stalls 3.6 mm short with it, 2-core CPU), a grasp on the +y side pulls it there
SIDEWAYS = {
    "scene": "patch",
    "grippers": [{"point": [0.05, 0.0, 0.0]}],
    "targets": [{"point": [0.0, 0.025, 0.0], "goal_offset_mm": [0.0, 5.0, 0.0]}],
}


@pytest.fixture(scope="module")
def sideways():
    scene, plant, task, cfg = build_scenario(parse_scenario(SIDEWAYS))
    config = GraspConfig(candidates=16, local_candidates=4, second_gripper=False)
    sel = GraspSelector(scene, task, plant.state, config, rate_limit=cfg.rate_limit)
    return scene, task, sel, sel.select()


def test_candidates_lie_on_the_reachable_surface_away_from_clamps_ties_and_targets():
    liver = make_scene("liver")
    target = np.array([[-0.045, -0.02, 0.07]])
    pts = candidate_points(liver, 40, target)
    assert pts.shape == (40, 3)
    nodes = liver.mesh.nodes
    v = liver.surface_vertices
    assert all(np.linalg.norm(v - p, axis=1).min() == 0.0 for p in pts)  # display-surface vertices themselves
    held = [liver.grasped_nodes(p) for p in pts]
    assert sum(len(h) > 1 for h in held) > 30  # between the 16 mm grid's nodes: a jaw of several nodes
    near = np.array([h[np.argmin(np.linalg.norm(nodes[h] - p, axis=1))] for h, p in zip(held, pts, strict=True)])
    assert set(near) <= set(surface_nodes(liver.mesh.tets)) & set(liver.tissue_nodes)
    tied = set(np.asarray(liver.attachments.nodes_a).ravel()) | set(np.asarray(liver.attachments.nodes_b).ravel())
    assert not set(near) & set(liver.fixed) and not set(np.concatenate(held)) & tied
    assert np.linalg.norm(pts - target, axis=1).min() >= liver.grasp_radius
    assert np.min(np.linalg.norm(pts[:, None] - nodes[liver.fixed][None], axis=2)) > liver.grasp_radius
    assert len(np.unique(pts, axis=0)) == 40
    np.testing.assert_array_equal(candidate_points(liver, 40, target), pts)  # deterministic


def test_the_selected_grasp_reaches_the_goal_with_less_strain_than_the_preselected_one(sideways):
    scene, task, sel, ranked = sideways
    assert len(ranked) == 1 + 16 + 4 and sum(s.preselected for s in ranked) == 1
    fine = [s for s in ranked if s.refined]  # the best 3 and the preselected grasp, re-scored at 10 x 10: first
    assert len(fine) == 4 and all(s.refined for s in ranked[:4]) and fine[0].score <= min(s.score for s in fine)
    assert [s.score for s in ranked[4:]] == sorted(s.score for s in ranked[4:])
    best, pre = ranked[0], next(s for s in ranked if s.preselected)
    assert best.reached and best.peak_strain < pre.peak_strain - 0.02, (best.to_json(), pre.to_json())
    assert not best.preselected  # another grasp pulls (or pushes) the target there
    assert np.linalg.norm(best.points[0] - task.rest_points[0]) >= scene.grasp_radius
    assert best.peak_strain <= task.strain_limit


def test_the_score_of_one_set_does_not_depend_on_the_batch(sideways):
    scene, task, sel, ranked = sideways
    coarse = next(s for s in ranked if not s.refined)
    alone = sel.score(coarse.points[None])[0]
    assert alone.score == pytest.approx(coarse.score, rel=1e-4)
    np.testing.assert_allclose(alone.final_error, coarse.final_error, atol=1e-6)


def test_with_no_set_predicted_to_reach_the_preselected_grasp_stays_first_unless_another_is_clearly_better(sideways):
    scene, task, sel, _ = sideways
    assert sel.config.keep_margin == 0.5

    def score(e_mm, pre=False, reached=False, strain=0.1):
        return GraspScore(points=np.zeros((1, 3)), final_error=np.array([e_mm * 1e-3]), peak_strain=strain,
                          peak_force=1.0, reached=reached, score=e_mm, displacement=np.zeros((1, 3)),
                          preselected=pre)  # fmt: skip

    pre = score(9.31, pre=True)
    best = score(6.62)
    assert [s is pre for s in sel._keep_preselected([best, pre])] == [True, False]  # 0.71 x: not clearly better
    best = score(4.5)
    assert sel._keep_preselected([best, pre])[0] is best  # under half its error
    reached = score(2.0, reached=True)
    assert sel._keep_preselected([reached, pre])[0] is reached
    unsafe = score(9.31, pre=True, strain=1.1 * task.strain_limit)  # predicted over a limit: no reason to keep it
    assert sel._keep_preselected([score(6.62), unsafe])[0] is not unsafe


def test_a_batch_probing_in_its_servo_state_scores_as_one_probing_apart(sideways, monkeypatch):
    """The probe's worlds held in the chunk's state (as on CUDA for the refined batches) give the same plans as the
    probe stepped in a state of its own (world 0 restored after it)."""
    import control.grasp_servo as grasp_servo

    scene, task, sel, ranked = sideways
    sets = np.array([s.points for s in ranked[:3]])
    apart = sel.score(sets)
    monkeypatch.setattr(grasp_servo, "probe_in_state", lambda device, copy_worlds: True)
    held = sel.score(sets)
    for a, b in zip(apart, held, strict=True):
        np.testing.assert_allclose(b.final_error, a.final_error, atol=1e-7)
        assert b.peak_strain == pytest.approx(a.peak_strain, abs=1e-7) and b.stop == a.stop
        np.testing.assert_allclose(b.displacement, a.displacement, atol=1e-7)


def test_a_plan_with_the_margin_goes_first_and_without_one_a_second_gripper_is_tried(sideways, monkeypatch):
    """The tiers of ``select``: a set within PREFER_FRACTION of every limit ranks before one only within
    ACCEPT_FRACTION (whatever their scores), and with one gripper and no preferred set, pairs are scored too."""
    from control.grasp import ACCEPT_FRACTION, PREFER_FRACTION

    scene, task, sel, _ = sideways
    lim = task.strain_limit
    close = 0.5 * (PREFER_FRACTION + ACCEPT_FRACTION) * lim  # accepted, not preferred

    def fake_scores(single_strain: float):
        def score(sets, solver=None, goals=None):
            out = []
            for i, pts in enumerate(np.asarray(sets, float)):
                strain = single_strain if len(pts) == 1 else 0.6 * lim
                out.append(GraspScore(points=pts, final_error=np.array([1e-3]), peak_strain=strain, peak_force=1.0,
                                      reached=True, score=1.0 + 0.01 * i + (0.5 if len(pts) == 2 else 0.0),
                                      displacement=np.zeros_like(pts), accepted=strain <= ACCEPT_FRACTION * lim,
                                      preferred=strain <= PREFER_FRACTION * lim))  # fmt: skip
            return out

        return score

    monkeypatch.setattr(sel, "config", dataclasses.replace(sel.config, second_gripper=True))
    monkeypatch.setattr(sel, "score", fake_scores(close))
    ranked = sel.select()
    assert ranked[0].num_grippers == 2 and ranked[0].preferred  # the pair's worse score, but its margin
    after = ranked[[i for i, s in enumerate(ranked) if not s.preferred][0]]
    assert after.num_grippers == 1 and after.accepted and after.refined  # then the single the check accepts
    monkeypatch.setattr(sel, "score", fake_scores(0.5 * lim))  # a single with the margin: no second gripper
    assert all(s.num_grippers == 1 for s in sel.select())


TWO_GRIPPERS = {
    "scene": "triangulation",
    "targets": [{"point": [-0.05417, -0.06483, 0.028], "goal_offset_mm": [-3.3, -3.6, 0.0]},
                {"point": [-0.03718, 0.05721, 0.06412], "goal_offset_mm": [-5.1, 1.8, -1.4]}],
    "safety": {"strain_limit": 0.25, "force_limit_n": 8.0},
}  # fmt: skip


def test_two_grippers_are_chosen_in_pairs():
    scene, plant, task, cfg = build_scenario(parse_scenario(TWO_GRIPPERS))
    config = GraspConfig(candidates=10, local_candidates=0, pair_top=2, substeps=2, iterations=2, plan_steps=6)
    ranked = GraspSelector(scene, task, plant.state, config).select()
    assert all(s.points.shape == (2, 3) for s in ranked)
    # the preselected pair, each gripper's candidates (the budget of 10 split in two), the 2 x 2 best pairs
    assert 1 + 2 * 5 < len(ranked) <= 1 + 2 * 5 + 4
    pairs = [
        s for s in ranked if not any(np.allclose(p, q) for p, q in zip(s.points, scene.gripper_points, strict=True))
    ]
    assert pairs and all(np.linalg.norm(s.points[0] - s.points[1]) > 2 * scene.grasp_radius for s in pairs)


def test_bad_settings_are_refused():
    with pytest.raises(ValueError, match="GraspConfig.candidates"):
        GraspConfig(candidates=0)
    with pytest.raises(ValueError, match="no reachable grasp point"):
        candidate_points(make_scene("patch"), 4, np.zeros((1, 3)), clearance=1.0)


def test_a_scenario_gripper_at_auto_is_selected_and_reaches_the_goal():
    from control.runner import run_scenario
    from control.scenario import ScenarioError

    data = {
        **SIDEWAYS,
        "grippers": [{"point": "auto"}],
        "grasp": {"candidates": 12, "local_candidates": 4},
        "run": {"max_iterations": 40},
    }
    sc = parse_scenario(data)
    assert sc.auto_grippers == [0]
    r = run_scenario(sc)
    assert r.success, r.message
    assert r.grasp["sets"] == 17 and not np.allclose(r.grasp["selected_mm"], [[50.0, 0.0, 0.0]])
    assert r.grasp["best"][0]["reached"] and r.peak_strain <= r.strain_limit
    pre = run_scenario(parse_scenario(SIDEWAYS | {"run": {"max_iterations": 40}}))  # the given grasp does not get there
    assert not pre.success and min(pre.final_error_mm) > 2.5
    with pytest.raises(ScenarioError, match="grippers\\[0\\].point must be"):
        parse_scenario({**data, "grippers": [{"point": "best"}]})


def test_a_goal_offset_stays_where_the_user_set_it_when_the_grasp_is_selected():
    """An offset is from the target as settled on the start grasp; the grasp selected settles the liver otherwise
    (a target near it rests higher), and the run goes on toward the point the selection planned for."""
    from control.runner import scenario_setup, scenario_targets, select_grasps

    data = {"scene": "liver", "grippers": [{"point": "auto"}],
            "targets": [{"vertex": 2267, "goal_offset_mm": [-0.6, 0.7, 5.8]}],
            "grasp": {"candidates": 4, "local_candidates": 4, "refine": 1, "second_gripper": False}}  # fmt: skip
    setup = scenario_setup(parse_scenario(data))
    start = setup.settings.make_plant(setup.plant_scene)
    tet, w, seen, _ = scenario_targets(setup, start)
    chosen, _, _ = select_grasps(setup)
    assert not np.allclose(chosen.scene.gripper_points, setup.scene.gripper_points)
    plant = chosen.settings.make_plant(chosen.plant_scene)
    np.testing.assert_allclose(scenario_targets(chosen, plant)[2], seen)
    moved = plant.points(tet, w) - start.points(tet, w)  # the same material point, settled on the other grasp
    assert np.linalg.norm(moved) > 1e-3  # so an offset taken again would have been another goal


def test_the_hold_masks_of_a_copy_are_the_scenes(sideways):
    """The selector's per-copy tissue-strain mask and jaw regions (control.grasp_servo.HoldMasks, the fixed parts
    computed once) are those Scene.build gives the same grasp, on the patch and on the liver (tissue nodes,
    ligaments), for one and two grippers."""
    target = {"point": [-0.045, -0.02, 0.07], "goal_offset_mm": [0.0, 0.0, 10.0]}
    liver = build_scenario(parse_scenario({"scene": "liver", "targets": [target]}))
    liver_sel = GraspSelector(liver[0], liver[2], liver[1].state, GraspConfig(candidates=4))
    for scene, task, sel in ((sideways[0], sideways[1], sideways[2]), (liver[0], liver[2], liver_sel)):
        pts = candidate_points(scene, 6, task.rest_points)
        for points in (pts[[0]], pts[[1]], pts[[0, 3]], pts[[2]]):
            model = scene.with_grippers(points).build()
            monitored, jaw = sel.ctx.masks(points, grasp_nodes(scene, points))
            np.testing.assert_array_equal(monitored, model.tet_strain_monitored_np)
            np.testing.assert_array_equal(jaw, model.tet_jaw_np)
            assert 0 < monitored.sum() < len(monitored) and set(jaw[jaw >= 0]) == set(range(len(points)))
            assert not np.any(monitored & (jaw >= 0))  # a held tet counts in its jaw's strain, not the tissue's


@pytest.mark.skipif(not wp.is_cuda_available(), reason="needs a CUDA device")
def test_the_servo_replayed_from_a_cuda_graph_scores_as_plain_launches(monkeypatch):
    """On CUDA the servo's step is captured once and replayed (control.grasp_batch._GraphStep); the scores must be
    those of plain launches (the parallel schedule is deterministic), and the graph must have been used; a later
    batch, captured on its first call, scores the same."""
    import control.grasp as grasp
    import control.grasp_batch as batch

    scene, plant, task, cfg = build_scenario(parse_scenario({**SIDEWAYS, "run": {"device": "cuda"}}))
    sel = GraspSelector(scene, task, plant.state, GraspConfig(candidates=6, local_candidates=2, refine=0),
                        device="cuda", rate_limit=cfg.rate_limit)  # fmt: skip
    sets = grasp.candidate_points(scene, 6, task.rest_points)[:, None]
    captured = []
    launch = wp.capture_launch
    monkeypatch.setattr(batch.wp, "capture_launch", lambda g: (captured.append(g), launch(g))[1])
    with_graph = sel.score(sets)  # the device's first step runs uncaptured (it loads the modules), then the graph
    assert captured, "the servo never replayed a graph"
    assert any(d.startswith("cuda") for d in batch._GraphStep._warm_devices)
    again = sel.score(sets)  # a later batch captures on its first call
    monkeypatch.setattr(batch._GraphStep, "graphs", False)
    plain = sel.score(sets)
    for scores in (with_graph, again):
        for a, b in zip(scores, plain, strict=True):
            np.testing.assert_allclose(a.final_error, b.final_error, atol=1e-6)
            assert a.peak_strain == pytest.approx(b.peak_strain, abs=1e-6)


@pytest.mark.parametrize("scenario", ["sideways", "triangulation"])
def test_a_batch_split_among_cpu_threads_scores_as_one_piece(scenario, monkeypatch):
    """On the CPU a batch's copies step in chunks on threads of their own (control.grasp_batch): the copies never
    interact, so every score must be the one-thread score bit for bit, for one gripper and for two."""
    import sim.cpu_threads as ct

    spec = SIDEWAYS if scenario == "sideways" else TWO_GRIPPERS
    scene, plant, task, cfg = build_scenario(parse_scenario(spec))
    config = GraspConfig(
        candidates=6,
        local_candidates=0,
        refine=0,
        pair_top=2,
        substeps=2,
        iterations=2,
        plan_steps=6,
        second_gripper=False,
    )
    sel = GraspSelector(scene, task, plant.state, config, rate_limit=cfg.rate_limit)
    sets = np.array([s.points for s in sel.select()])  # (C, G, 3), the preselected set among them
    assert len(sets) >= 5
    out = {}
    for n in (1, 2, 3):
        monkeypatch.setenv(ct.ENV, str(n))
        for _ in range(2):  # the first call of a split runs its chunks one after another (the modules' load)
            out[n] = sel.score(sets)
    for n in (2, 3):
        for a, b in zip(out[1], out[n], strict=True):
            np.testing.assert_array_equal(a.final_error, b.final_error)
            np.testing.assert_array_equal(a.displacement, b.displacement)
            assert (a.peak_strain, a.peak_force, a.score) == (b.peak_strain, b.peak_force, b.score)
    errors = [s.final_error.max() for s in out[1]]
    assert max(errors) - min(errors) > 1e-4  # the copies differ: a chunk scored as another would show
