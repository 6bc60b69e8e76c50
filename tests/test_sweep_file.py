"""Sweep files (control/sweep_file.py) and their expansion into runs (control/sweep.py): the keys, ranges, groups,
seeds, suites and --set, the one-line errors of bad files, and the paper's protocol as the shipped sweep that
``tissue-mppi experiment`` plans from (its runs.jsonl keys as before). No simulation here."""

from __future__ import annotations

import builtins
import json

import pytest

from control.sweep import expand
from control.sweep_file import SweepError, load_sweep, parse_sweep, value_range
from tests.test_reliability import assert_one_line_error, in_process

PATCHES = ["patch_1", "patch_2"]


def _sweep(**data):
    return parse_sweep({"scenarios": PATCHES, **data}, "s.toml")


def test_every_combination_of_the_varied_settings_runs_each_scenario_and_seed_in_order():
    sw = _sweep(seeds=[0, 3], repeats=2, set={"run": {"max_iterations": 7}},
                vary={"predictor": {"stiffness_scale": [0.5, 1.0]}, "controller.rollouts": [8, 16, 24]})  # fmt: skip
    runs = expand(sw)
    assert len(runs) == 2 * 3 * 2 * 2 * 2
    assert sw.varied == ["predictor.stiffness_scale", "controller.rollouts"]
    first = runs[0]
    assert first.params == {"predictor.stiffness_scale": 0.5, "controller.rollouts": 8}
    assert first.settings == {"run": {"max_iterations": 7, "seed": 0}, "predictor": {"stiffness_scale": 0.5},
                              "controller": {"rollouts": 8}}  # fmt: skip
    # the first varied setting slowest, then scenario, seed and repeat
    order = [(r.params["predictor.stiffness_scale"], r.params["controller.rollouts"], r.name, r.seed, r.repeat)
             for r in runs[:9]]  # fmt: skip
    assert order[:5] == [(0.5, 8, "patch_1", 0, 0), (0.5, 8, "patch_1", 0, 1), (0.5, 8, "patch_1", 3, 0),
                         (0.5, 8, "patch_1", 3, 1), (0.5, 8, "patch_2", 0, 0)]  # fmt: skip
    assert order[8] == (0.5, 16, "patch_1", 0, 0)
    assert len({r.key for r in runs}) == len(runs)  # every run its own key
    assert runs[0].path.endswith("control/scenarios/patch_1.toml") and runs[0].scenario["scene"] == "patch"


def test_without_seeds_a_run_keeps_its_scenarios_seed():
    runs = expand(_sweep())
    assert [r.seed for r in runs] == [0, 0] and all("seed" not in r.settings.get("run", {}) for r in runs)


def test_ranges():
    assert value_range({"start": 16, "stop": 64, "step": 16}, "x") == [16, 32, 48, 64]
    assert value_range({"start": 0.4, "stop": 1.0, "step": 0.2}, "x") == [0.4, 0.6, 0.8, 1.0]  # stop included
    assert value_range({"start": 0.5, "stop": 2.0, "num": 4}, "x") == [0.5, 1.0, 1.5, 2.0]
    assert value_range({"start": 1.0, "stop": 100.0, "num": 3, "log": True}, "x") == [1.0, 10.0, 100.0]
    assert value_range({"start": 3, "count": 4}, "x") == [3, 4, 5, 6]
    sw = _sweep(seeds={"start": 0, "count": 5}, vary={"controller": {"noise_std_mm": {"start": 1, "stop": 2,
                                                                                      "num": 3}}})  # fmt: skip
    assert sw.groups[0].seeds == (0, 1, 2, 3, 4)
    assert sw.groups[0].vary["controller.noise_std_mm"] == (1.0, 1.5, 2.0)  # a float setting gets floats


def test_groups_inherit_the_top_level_and_merge_its_set():
    sw = parse_sweep({"scenarios": ["patch_1"], "seeds": [0, 1], "set": {"run": {"max_iterations": 9},
                      "controller": {"rollouts": 8}},
                      "groups": [{"name": "a"}, {"name": "b", "seeds": [5], "set": {"controller": {"rollouts": 12}},
                                 "scenarios": ["patch_3"]}]})  # fmt: skip
    a, b = sw.groups
    assert a.seeds == (0, 1) and a.settings == {"run": {"max_iterations": 9}, "controller": {"rollouts": 8}}
    assert b.seeds == (5,) and b.settings == {"run": {"max_iterations": 9}, "controller": {"rollouts": 12}}
    runs = expand(sw)
    assert [(r.group, r.name, r.seed) for r in runs] == [("a", "patch_1", 0), ("a", "patch_1", 1), ("b", "patch_3", 5)]


def test_set_flags_go_over_the_files_fixed_settings_but_not_what_it_varies():
    sw = _sweep(seeds=[0], set={"run": {"max_iterations": 7}}, vary={"controller.rollouts": [8, 16]})
    runs = expand(sw, {"run": {"max_iterations": 3}, "controller": {"horizon": 2}})
    assert all(r.settings["run"]["max_iterations"] == 3 and r.settings["controller"]["horizon"] == 2 for r in runs)
    with pytest.raises(SweepError, match=r"--set controller.rollouts: the sweep varies it"):
        expand(sw, {"controller": {"rollouts": 32}})
    with pytest.raises(SweepError, match=r"--set run.seed: the sweep varies it \(seeds\)"):
        expand(sw, {"run": {"seed": 4}})


def test_a_task_suite_expands_to_its_tasks_as_scenario_tables():
    from control.user_tasks import user_tasks

    sw = parse_sweep({"scenarios": [{"suite": "up60", "scene": "patch", "seed": 2, "count": 3, "grasp": "auto"}],
                      "seeds": [0]})  # fmt: skip
    runs = expand(sw)
    tasks = user_tasks("patch", 3, 2, "up60")
    assert [r.name for r in runs] == ["up60-patch-s2-000", "up60-patch-s2-001", "up60-patch-s2-002"]
    assert [r.scenario["targets"] for r in runs] == [t["targets"] for t in tasks]
    assert all(r.scenario["grippers"] == [{"point": "auto"}] for r in runs)


def test_the_shipped_sweeps_load_and_expand():
    study = expand(load_sweep("liver_study"))
    assert len(study) == 200 and {r.group for r in study} == {"configurations", "tasks"}
    protocol = expand(load_sweep("paper_protocol"))
    assert len(protocol) == 40 + 12 + 24 + 4 + 4 + 1  # tissue-mppi experiment's defaults
    grid = load_sweep("patch_mismatch_noise")
    assert grid.varied == ["predictor.stiffness_scale", "controller.noise_std_mm"] and len(expand(grid)) == 96


# the keys `tissue-mppi experiment` wrote into runs.jsonl before it planned from the sweep file (so that --resume
# takes an earlier experiment's runs): a few of each group of three protocols
LEGACY_KEYS = [
    '["patch", "patch_1", {}, {"device": "cpu", "max_iterations": 100, "seed": 1}]',
    '["patch_plain", "patch_4", {}, {"device": "cpu", "max_iterations": 100, "seed": 0, "variant": "plain"}]',
    '["sweep_64", "patch_1", {}, {"device": "cpu", "max_iterations": 100, "rollouts": 64, "seed": 0}]',
    '["liver", "liver_2", {}, {"device": "cpu", "seed": 1}, "liver"]',
    '["liver_plain", "liver_4", {}, {"device": "cpu", "max_iterations": 60, "seed": 0, "variant": "plain"}, "liver"]',
    '["triangulation", "triangulation", {}, {"device": "cpu", "seed": 1}, "liver"]',
    '["patch", "patch_2", {"substeps": 1}, {"device": "cuda", "max_iterations": 100, "seed": 0}, '
    '{"controller": {"noise_std_mm": 2.0}}]',
    '["triangulation", "triangulation", {"substeps": 1}, {"device": "cuda", "seed": 0}, "liver-fine", '
    '{"controller": {"noise_std_mm": 2.0}}]',
]


def test_the_experiment_plans_from_the_shipped_sweep_with_the_keys_of_earlier_run_logs():
    from control.experiment import Protocol, plan

    one = plan(Protocol(repeats=2, plain_repeats=1, rollout_sweep=[16, 64], sweep_repeats=1, liver_repeats=2))
    assert len(one) == 8 + 4 + 8 + 8 + 4 + 2
    assert [r.group for r in one][12:20] == ["sweep_16"] * 4 + ["sweep_64"] * 4  # M outer, as before
    two = plan(Protocol(repeats=1, plain_repeats=0, sweep_repeats=0, device="cuda", liver_plain=False,
                        config={"substeps": 1}, settings={"controller": {"noise_std_mm": 2.0}}))  # fmt: skip
    keys = {r.key for r in one + two}
    assert all(k in keys for k in LEGACY_KEYS), [k for k in LEGACY_KEYS if k not in keys]
    assert [r.group for r in two] == ["patch"] * 4 + ["liver"] * 4 + ["triangulation"]


# ---------------------------------------------------------------------------------------------- bad files
BAD = [
    ({"scenarios": PATCHES, "sceanrios": 1}, ["unknown key 'sceanrios' at the top level", "did you mean 'scenarios'"]),
    ({"seeds": [0]}, ["scenarios is missing"]),
    ({"scenarios": []}, ["scenarios must be a non-empty list"]),
    ({"scenarios": ["no_such"]}, ["scenarios[0]: scenario file 'no_such' does not exist", "shipped scenarios: ",
                                  "patch_1"]),
    ({"scenarios": PATCHES, "vary": {"predictor": {"stifness_scale": [1.0]}}},
     ["vary.predictor.stifness_scale: no such setting", "did you mean predictor.stiffness_scale?"]),
    ({"scenarios": PATCHES, "vary": {"controller": {"stiffness_scale": [1.0]}}},
     ["vary.controller.stiffness_scale: no such setting", "did you mean predictor.stiffness_scale?"]),
    ({"scenarios": PATCHES, "vary": {"predictor": {"stiffness_scale": [0.5, 50.0]}}},
     ["vary.predictor.stiffness_scale = 50.0 is out of range: must be a number in [0.05, 20]"]),
    ({"scenarios": PATCHES, "vary": {"controller": {"rollouts": ["many"]}}},
     ["vary.controller.rollouts must be an integer, got 'many' (str)"]),
    ({"scenarios": PATCHES, "vary": {"controller": {"variant": ["plain", "fancy"]}}},
     ["vary.controller.variant = 'fancy' is out of range: must be one of ('improved', 'plain')"]),
    ({"scenarios": PATCHES, "vary": {"controller": {"rollouts": [8, 8]}}}, ["lists 8 twice"]),
    ({"scenarios": PATCHES, "vary": {"controller": {"rollouts": []}}}, ["must be a non-empty list"]),
    ({"scenarios": PATCHES, "vary": {"controller": {"rollouts": {"start": 8}}}}, ["a range is { start = a, stop"]),
    ({"scenarios": PATCHES, "vary": {"controller": {"rollouts": {"start": 8, "stop": 4, "step": 2}}}},
     ["never reaches stop"]),
    ({"scenarios": PATCHES, "set": {"run": {"max_iterations": 0}}},
     ["set.run.max_iterations = 0 is out of range: must be an integer in [1, 100000]"]),
    ({"scenarios": PATCHES, "set": {"run": {"seed": 1}}}, ["set.run.seed: give the seeds as seeds = [0, 1, ...]"]),
    ({"scenarios": PATCHES, "set": {"controller": {"rollouts": 8}}, "vary": {"controller": {"rollouts": [16]}}},
     ["a setting is either fixed or varied"]),
    ({"scenarios": PATCHES, "seeds": [0, -1]}, ["seeds must be a non-empty list of integers in [0, 2147483648)"]),
    ({"scenarios": PATCHES, "repeats": 0}, ["repeats = 0 is not allowed: must be an integer in [1, 10000]"]),
    ({"scenarios": PATCHES, "fine_scene": "yes"}, ["fine_scene = 'yes' is not allowed: must be true, false or"]),
    ({"scenarios": PATCHES, "config": {"rolouts": 3}}, ["config:", "allowed fields:", "rollouts"]),
    ({"scenarios": [{"suite": "sideways", "scene": "liver", "count": 2}]},
     ["scenarios[0].suite = 'sideways' is not allowed: must be one of up60, above"]),
    ({"scenarios": [{"suite": "up60", "scene": "liver", "count": 0}]},
     ["scenarios[0].count = 0 is not allowed: must be an integer in [1, 10000]"]),
    ({"scenarios": [{"suite": "up60", "scene": "liver", "count": 2, "grasp": "best"}]},
     ["grasp = 'best' is not allowed: must be one of scene, auto"]),
    ({"scenarios": [{"suite": "up60", "count": 2}]}, ["scenarios[0] needs scene ="]),
    ({"scenarios": PATCHES, "groups": [{"name": "a"}, {"name": "a"}]}, ["groups[1].name = 'a' is used twice"]),
    ({"scenarios": PATCHES, "groups": [{"seeds": [0]}]}, ['groups[0] needs name = "..."']),
    ({"scenarios": PATCHES, "groups": [{"name": "a", "vary": {"run": {"max_iterations": [0]}}}]},
     ["groups[0].vary.run.max_iterations = 0 is out of range"]),
    ({"scenarios": ["patch_1", "patch_1"]}, ["is listed twice"]),
]  # fmt: skip


@pytest.mark.parametrize("data,words", BAD, ids=[f"bad{i}" for i in range(len(BAD))])
def test_a_bad_sweep_is_refused_in_one_line_naming_the_key_and_what_is_allowed(data, words):
    with pytest.raises(SweepError) as e:
        expand(parse_sweep(data, "s.toml"))
    text = str(e.value)
    assert "\n" not in text and text.startswith("s.toml: "), text
    for w in words:
        assert w in text, (w, text)


def _toml(path, text: str) -> str:
    path.write_text(text)
    return str(path)


def test_the_command_says_one_line_for_a_bad_file_a_bad_flag_and_missing_ray(tmp_path, capsys, monkeypatch):
    bad = _toml(tmp_path / "bad.toml", 'scenarios = ["patch_1"]\n[vary]\nrun.max_iterations = [5, -1]\n')
    assert_one_line_error(in_process(capsys, "sweep", bad), "bad.toml: vary.run.max_iterations = -1 is out of range")
    assert_one_line_error(in_process(capsys, "sweep", str(tmp_path / "none.toml")), "does not exist",
                          "shipped sweeps: ", "paper_protocol, patch_mismatch_noise")  # fmt: skip
    broken = _toml(tmp_path / "broken.toml", "scenarios = [\n")
    assert_one_line_error(in_process(capsys, "sweep", broken), "not valid TOML")
    good = _toml(tmp_path / "good.toml", 'scenarios = ["patch_1"]\n')
    assert_one_line_error(in_process(capsys, "sweep", good, "--set", "controller.rollouts=1"),
                          "controller.rollouts = 1 is out of range: must be an integer in [2, 100000]")  # fmt: skip
    assert_one_line_error(in_process(capsys, "sweep", good, "--workers", "2"), "are for Ray: add --ray")
    real_import = builtins.__import__

    def no_ray(name, *args, **kw):
        if name == "ray" or name.startswith("ray."):
            raise ModuleNotFoundError("No module named 'ray'", name="ray")
        return real_import(name, *args, **kw)

    monkeypatch.setattr(builtins, "__import__", no_ray)
    assert_one_line_error(in_process(capsys, "sweep", good, "--ray"), 'pip install -e ".[ray]"')


def test_dry_run_lists_the_runs_and_writes_nothing(tmp_path, capsys):
    good = _toml(tmp_path / "good.toml", 'scenarios = ["patch_1", "patch_2"]\nseeds = [0, 1]\n'
                 "[vary]\ncontroller.rollouts = [8, 16]\n")  # fmt: skip
    p = in_process(capsys, "sweep", good, "--dry-run", "--out-dir", str(tmp_path / "out"))
    assert p.returncode == 0, p.stderr
    assert "8 runs in 1 group; varied: controller.rollouts; devices: cpu" in p.stdout
    assert "patch_2 controller.rollouts=16 seed 1" in p.stdout and not (tmp_path / "out").exists()
    json.dumps([r.key for r in expand(load_sweep(good))])  # keys are JSON text
