"""``tissue-mppi experiment``: the paper's protocol on the shipped scenarios, written as a Markdown report."""

from __future__ import annotations

from pathlib import Path

from app.cli_settings import keys, parse_sets, set_flag, with_settings_help

# the scenario keys the protocol sets in every run, and the flag that sets them instead
PROTOCOL_KEYS = {
    "run.seed": "the protocol's seeds are 0..N-1: use --repeats, --liver-repeats, --plain-repeats, --sweep-repeats",
    "run.device": "use --device",
    "run.max_iterations": "use --max-iterations (the patch runs; the liver runs keep their scenario's)",
    "controller.variant": "the protocol runs both variants: --plain-repeats 0 and --no-liver-plain skip the plain runs",
}
SET_KEYS = keys(exclude=PROTOCOL_KEYS)


@with_settings_help(SET_KEYS, "Settings for --set SECTION.KEY=VALUE, applied to every scenario of the protocol before "
                    "its own seed, M (in the sweep) and variant (the keys of a scenario file; lengths in mm where the "
                    "key ends in _mm):")  # fmt: skip
def experiment_cmd(
    repeats: int = 10,
    device: str = "cpu",
    out_dir: Path = Path("results/experiment"),
    resume: bool = False,
    max_iterations: int = 100,
    plain_repeats: int = 3,
    rollout_sweep: list[int] = [16, 32, 64],  # noqa: B006
    sweep_repeats: int = 2,
    liver: bool = True,
    liver_plain: bool = True,
    triangulation: bool = True,
    liver_repeats: int = 1,
    fine_liver: bool | None = None,
    config: str = "",
    sets: set_flag("a setting (listed above) for every scenario, as [SECTION] KEY = VALUE in a scenario file") = (),
) -> int:
    """Run the patch targets x REPEATS seeds (improved and plain MPPI), a rollout sweep, the 4 liver
    configurations and the triangulation; write OUT_DIR/README.md (tables beside the paper's numbers,
    naming the machine), PNGs and runs.json.

    Each finished run is appended to OUT_DIR/runs.jsonl as it ends; --resume skips the runs already there.
    Ctrl-C stops after the runs finished so far: their report is written, marked incomplete.

    Args:
        repeats: seeds per patch target (paper: 50).
        device: cpu, cuda or cuda:N.
        out_dir: where the report goes (bench/results/experiment/<card>-<commit>/ hold the committed ones: pass one to
            regenerate it).
        resume: continue an experiment in OUT_DIR: runs already in its runs.jsonl are not run again.
        max_iterations: per patch run.
        plain_repeats: seeds per patch target for plain MPPI (eqs. 11-14); 0 skips.
        rollout_sweep: values of M for the sweep (paper: 300 500 700, affordable on a GPU).
        sweep_repeats: seeds per patch target and M.
        liver: run the liver configurations (--no-liver skips them).
        liver_plain: also run the liver configurations with plain MPPI (60 iterations at most; not with --no-liver).
        triangulation: run the triangulation (--no-triangulation skips it).
        liver_repeats: seeds per liver configuration and for the triangulation.
        fine_liver: run the liver scenarios on liver-fine / triangulation-fine (default: on CUDA only).
        config: a JSON object of MPPIConfig fields (SI units) applied to every run after the device's defaults,
            e.g. '{"substeps": 1}' for a predictor of 1 substep.
    """
    import dataclasses
    import json

    from control.experiment import Protocol, run_experiment
    from control.mppi import MPPIConfig
    from sim.checks import check_device
    from sim.files import output_dir

    settings = parse_sets(sets, SET_KEYS, PROTOCOL_KEYS, "tissue-mppi experiment")
    try:
        overrides = json.loads(config) if config else {}
        if not isinstance(overrides, dict):
            raise ValueError("not a JSON object")
        dataclasses.replace(MPPIConfig(), **overrides)  # names the bad field or value before anything runs
    except (ValueError, TypeError) as e:
        fields = sorted(f.name for f in dataclasses.fields(MPPIConfig))
        raise SystemExit(f"error: --config {config!r}: {e}; allowed fields: {', '.join(fields)}") from None

    if repeats < 1 or plain_repeats < 0 or sweep_repeats < 0 or any(m < 2 for m in rollout_sweep) or liver_repeats < 1:
        raise SystemExit(
            "error: --repeats and --liver-repeats must be >= 1, --plain-repeats / --sweep-repeats >= 0, "
            "--rollout-sweep >= 2"
        )
    check_device(device)
    out_dir = output_dir(out_dir, "--out-dir")  # before anything runs
    p = Protocol(repeats=repeats, device=device, max_iterations=max_iterations, plain_repeats=plain_repeats,
                 rollout_sweep=list(rollout_sweep) if sweep_repeats else [], sweep_repeats=sweep_repeats,
                 liver=liver, liver_plain=liver_plain, triangulation=triangulation, config=overrides,
                 liver_repeats=liver_repeats, fine_liver=fine_liver, settings=settings)  # fmt: skip
    outcome = run_experiment(p, out_dir, log=lambda s: print(s, flush=True), resume=resume)
    if not outcome.complete:
        print(f"interrupted (Ctrl-C) after {outcome.finished} of {outcome.planned} runs; wrote the partial report "
              f"{outcome.report} (marked INCOMPLETE) and {out_dir / 'runs.jsonl'}; --resume continues")  # fmt: skip
        return 130
    print(f"wrote {outcome.report}, {out_dir / 'runs.json'} and {out_dir / 'runs.jsonl'}")
    return 0
