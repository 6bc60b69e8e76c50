"""One description of each setting (control/settings.py): bounds, units and the scenario schema derived from it."""

from __future__ import annotations

import dataclasses

import pytest

from control.grasp import GraspConfig
from control.identify import IdentifyConfig
from control.loop import RunConfig
from control.mppi import MPPIConfig
from control.plant import PlantConfig
from control.scenario import SCHEMA, ScenarioError, parse_scenario
from control.settings import describe, parse_bounds, replace_from, setting, validate
from control.task import CostWeights, Task


def test_schema_is_the_config_fields_with_a_section():
    assert {s: set(keys) for s, keys in SCHEMA.items()} == {
        "plant": {"youngs_modulus", "poisson_ratio", "substeps", "iterations"},
        "predictor": {"stiffness_scale", "substeps", "iterations"},
        "controller": {"variant", "rollouts", "horizon", "dt", "temperature", "ess_fraction", "noise_std_mm",
                       "noise_beta", "rate_limit_mm", "adaptive_temperature", "zero_sample", "plan_seed"},
        "cost": {"tracking", "terminal", "control_rate", "smoothness", "strain", "force"},
        "safety": {"strain_limit", "jaw_strain_limit", "force_limit_n"},
        "run": {"tolerance_mm", "max_iterations", "seed", "device", "check_reach", "patience"},
        "identification": {"enabled", "substeps", "iterations", "position_noise_mm", "force_noise", "force_noise_rel",
                           "prior_std", "process_std", "fd_step", "gauss_newton_iterations", "probe_copies",
                           "probe_step", "step_limit", "factor_range", "observe"},
        "grasp": {"candidates", "local_candidates", "local_radius_mm", "target_clearance_mm", "plan_steps",
                  "settle_steps", "probe_mm", "damping",
                  "stop_fraction", "hold_speed", "patience", "strain_weight", "force_weight", "pair_top",
                  "rate_limit_mm", "substeps",
                  "iterations", "youngs_modulus", "max_copies", "gravity", "refine", "refine_substeps",
                  "refine_iterations", "keep_margin", "second_gripper", "pair_radius_mm", "pairs", "screen_pairs"},
    }  # fmt: skip
    # every key is a described field of one config class, and its default passes its own check
    for table in SCHEMA.values():
        for s in table.values():
            owners = (PlantConfig, MPPIConfig, CostWeights, Task, RunConfig, IdentifyConfig, GraspConfig)
            owner = next(c for c in owners if s.name in describe(c) and describe(c)[s.name].section == s.section)
            default = next(f.default for f in dataclasses.fields(owner) if f.name == s.name)
            assert s.in_range(default), s.name


def test_bounds_and_millimetres_in_one_place():
    assert parse_bounds("(0, 1]") == dict(lo=0.0, hi=1.0, lo_open=True, hi_open=False)
    assert parse_bounds(">= 2") == dict(lo=2.0, lo_open=False)
    with pytest.raises(ValueError, match="bounds"):
        parse_bounds("0..1")
    noise = describe(MPPIConfig)["noise_std"]
    assert noise.scenario_key == "noise_std_mm" and noise.shown_unit == "mm"
    assert noise.to_si(1.2) == pytest.approx(0.0012) and noise.to_display(0.0012) == pytest.approx(1.2)
    assert (
        noise.allowed_text() == "a number in [0, 50] (mm)" and noise.allowed_text(False) == "a number in [0, 0.05] (m)"
    )
    cfg = replace_from(MPPIConfig(), "controller", {"noise_std_mm": 2, "rollouts": 8, "not_mine": 1})
    assert cfg.noise_std == pytest.approx(0.002) and isinstance(cfg.noise_std, float) and cfg.rollouts == 8
    assert replace_from(Task([0], [[0.25] * 4], [[0, 0, 0]], [[0, 0, 0]]), "run", {"tolerance_mm": 1.5}).tolerance == (
        pytest.approx(0.0015)
    )


def test_the_description_checks_its_dataclass():
    with pytest.raises(
        ValueError, match=r"MPPIConfig.rollouts = 1 is not allowed: must be an integer in \[2, 100000\]"
    ):
        MPPIConfig(rollouts=1)
    with pytest.raises(ValueError, match=r"MPPIConfig.horizon = 2.5 is not allowed: must be an integer"):
        MPPIConfig(horizon=2.5)
    with pytest.raises(ValueError, match=r"MPPIConfig.noise_std = nan"):
        MPPIConfig(noise_std=float("nan"))
    with pytest.raises(ValueError, match=r"Task.tolerance = 0 is not allowed: must be a number in \(0, 0.1\] \(m\)"):
        Task([0], [[0.25] * 4], [[0, 0, 0]], [[0, 0, 0]], tolerance=0)
    assert Task([0], [[0.25] * 4], [[0, 0, 0]], [[0, 0, 0]], force_limit=float("inf")).force_limit == float("inf")
    with pytest.raises(ValueError, match=r"PlantConfig.poisson_ratio = 0.5 is not allowed: must be a number in \(0, "):
        PlantConfig(poisson_ratio=0.5)
    with pytest.raises(ValueError, match=r"RunConfig.device = 'tpu'"):
        RunConfig(device="tpu")
    assert RunConfig(device="cuda:1").device == "cuda:1"
    assert MPPIConfig(max_colour_size=None).max_colour_size is None

    @dataclasses.dataclass
    class Own:
        n: int = setting(3, "[1, 5]", label="N")

    with pytest.raises(ValueError, match=r"Own.n = 6 is not allowed: must be an integer in \[1, 5\]"):
        validate(Own(6), "Own")


def test_scenario_errors_speak_in_the_files_units():
    base = {"scene": "patch", "targets": [{"point": [0.03, 0.0, 0.0], "goal_offset_mm": [-5.0, 0.0, 0.0]}]}
    with pytest.raises(ScenarioError, match=r"controller.rate_limit_mm = 60.0 is out of range: must be a number in "
                                            r"\(0, 50\] \(mm\)"):  # fmt: skip
        parse_scenario({**base, "controller": {"rate_limit_mm": 60.0}})
    with pytest.raises(ScenarioError, match=r"run.seed must be an integer, got 1.5"):
        parse_scenario({**base, "run": {"seed": 1.5}})
    with pytest.raises(ScenarioError, match=r"controller.variant = 'fancy' is out of range: must be one of"):
        parse_scenario({**base, "controller": {"variant": "fancy"}})
