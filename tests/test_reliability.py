"""Nothing lost, no tracebacks (issue 12): result files, interrupted runs, bad input, big meshes.

The command-line cases run ``python -m app.cli`` in a subprocess as a user would (exit status, one stderr
line); waits are on conditions (a line printed, a file grown), with generous limits, never fixed sleeps.
"""

from __future__ import annotations

import json
import resource
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from sim.files import OutputError, append_jsonl, atomic_file, output_path, read_jsonl, write_json

ROOT = Path(__file__).resolve().parents[1]
LIMIT_S = 600  # generous: a cold kernel cache on a loaded 2-core machine


def cli(*args: str, timeout: float = LIMIT_S, **kw) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "app.cli", *args], cwd=ROOT, capture_output=True, text=True,
                          timeout=timeout, **kw)  # fmt: skip


def in_process(capsys, *args: str) -> subprocess.CompletedProcess:
    """``tissue-mppi ARGS`` in this process (quicker than a subprocess), as a CompletedProcess."""
    from app.cli import main

    capsys.readouterr()
    code = 0
    try:
        main(list(args))
    except SystemExit as e:
        code = e.code if isinstance(e.code, int) else 1
    out = capsys.readouterr()
    return subprocess.CompletedProcess(list(args), code, out.out, out.err)


def assert_one_line_error(p: subprocess.CompletedProcess, *words: str) -> None:
    lines = [line for line in p.stderr.splitlines() if line.strip()]
    assert p.returncode == 2, (p.returncode, p.stdout, p.stderr)
    assert "Traceback" not in p.stderr and lines and lines[-1].startswith("error: "), p.stderr
    assert len([line for line in lines if not line.startswith("Warp ")]) == 1, p.stderr
    for w in words:
        assert w in lines[-1], (w, lines[-1])


def wait_for(condition, what: str, proc: subprocess.Popen | None = None, limit_s: float = LIMIT_S):
    """Poll ``condition()`` until it is truthy (returned), the process ends, or ``limit_s`` passes."""
    t_end = time.monotonic() + limit_s
    while time.monotonic() < t_end:
        value = condition()
        if value:
            return value
        if proc is not None and proc.poll() is not None:
            raise AssertionError(f"the process ended ({proc.returncode}) before {what}")
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}")


# ---------------------------------------------------------------------------------------------- result files
def test_atomic_write_keeps_the_old_file_when_the_write_fails(tmp_path):
    """A write cut off by a file size limit (RLIMIT_FSIZE, as `ulimit -f 1`) leaves the old file intact."""
    out = tmp_path / "r.json"
    out.write_text('{"good": true}\n')
    script = textwrap.dedent(f"""
        import resource, signal
        from sim.files import write_json
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # the write then fails with EFBIG instead of a signal
        resource.setrlimit(resource.RLIMIT_FSIZE, (1024, 1024))
        try:
            write_json({str(out)!r}, {{"error_mm": list(range(5000))}})
        except ValueError as e:  # sim.files.OutputError
            print("failed:", e)
    """)
    p = subprocess.run([sys.executable, "-c", script], cwd=ROOT, capture_output=True, text=True, timeout=LIMIT_S)
    assert f"failed: cannot write {out}: File too large; any earlier r.json is unchanged" in p.stdout, p.stderr
    assert out.read_text() == '{"good": true}\n'
    assert sorted(q.name for q in tmp_path.iterdir()) == ["r.json"]  # no temporary file left


def test_atomic_file_exception_mid_write_leaves_nothing(tmp_path):
    out = tmp_path / "x.npz"
    out.write_bytes(b"old")
    with pytest.raises(KeyboardInterrupt), atomic_file(out) as f:
        f.write(b"half")
        raise KeyboardInterrupt
    assert out.read_bytes() == b"old" and [q.name for q in tmp_path.iterdir()] == ["x.npz"]


def test_settle_write_failure_is_one_line_and_keeps_the_old_file(tmp_path):
    """settle under `ulimit -f 4` (4 KB): the 30 KB npz cannot be written; one line, the old file intact."""
    assert cli("settle", "--out", str(tmp_path / "warm.npz"), "--max-steps", "2").returncode in (0, 1)  # kernels
    out = tmp_path / "s.npz"
    out.write_bytes(b"old result")

    def limit():
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (4096, 4096))

    p = cli("settle", "--out", str(out), "--max-steps", "2", preexec_fn=limit)
    assert_one_line_error(p, f"cannot write {out}: File too large")
    assert out.read_bytes() == b"old result"
    assert sorted(q.name for q in tmp_path.iterdir()) == ["s.npz", "warm.npz"]


def test_strict_json_has_no_nan(tmp_path):
    path = write_json(tmp_path / "r.json", {"force": float("nan"), "strain": [1.0, float("inf")], "n": np.float32(2)})
    data = json.loads(path.read_text(), parse_constant=lambda c: pytest.fail(f"non-JSON token {c}"))
    assert data == {"force": None, "strain": [1.0, None], "n": 2.0}


def test_jsonl_cut_last_line_is_dropped(tmp_path):
    path = tmp_path / "runs.jsonl"
    append_jsonl(path, {"a": 1})
    with open(path, "a") as f:
        f.write('{"a": 2, "b"')  # a writer killed mid-line
    assert read_jsonl(path) == [{"a": 1}]


@pytest.mark.parametrize(
    "given, suffix, expect",
    [("out/noext", ".npz", "out/noext.npz"), ("r.json", ".json", "r.json"), ("a/b/r", ".json", "a/b/r.json")],
)
def test_output_path_names_the_real_file(tmp_path, given, suffix, expect):
    assert output_path(tmp_path / given, suffix) == tmp_path / expect
    assert (tmp_path / expect).parent.is_dir()


@pytest.mark.parametrize("given, words", [(".", "is a directory"), ("r.txt", "must end in .json"),
                                          ("/proc/x.json", "cannot write files in '/proc'")])  # fmt: skip
def test_output_path_refusals(tmp_path, given, words):
    with pytest.raises(OutputError, match=words):
        output_path(given if given.startswith("/") else tmp_path / given, ".json")


def test_run_out_a_directory_is_refused_before_the_run(tmp_path):
    """As a user sees it (a subprocess): one line, exit status 2, and the run never starts."""
    p = cli("run", "patch_1", "--out", str(tmp_path))
    assert_one_line_error(p, "--out", "is a directory")
    assert "converged" not in p.stdout  # nothing ran


def test_settle_out_in_proc_is_refused(capsys):
    assert_one_line_error(in_process(capsys, "settle", "--out", "/proc/x.npz"), "--out", "/proc")


def test_settle_out_without_extension_says_the_real_name(tmp_path):
    p = cli("settle", "--out", str(tmp_path / "noext"), "--max-steps", "3")
    assert p.returncode in (0, 1), p.stderr
    assert f"wrote {tmp_path / 'noext.npz'}" in p.stdout and (tmp_path / "noext.npz").exists()


# ---------------------------------------------------------------------------------------------- interruptions
UNREACHABLE = """
scene = "patch"
[[grippers]]
point = [0.05, 0.0, 0.0]
[[targets]]
point = [0.04, 0.0, 0.0]
goal_offset_mm = [-40.0, 0.0, 0.0]
[controller]
rollouts = 8
horizon = 2
[run]
max_iterations = 100000
check_reach = false
"""


def test_sigint_mid_run_writes_a_partial_result_marked_incomplete(tmp_path):
    toml = tmp_path / "far.toml"
    toml.write_text(UNREACHABLE)
    out = tmp_path / "r.json"
    out.write_text(json.dumps({"complete": True, "success": True, "iterations": 7}))  # an older result
    proc = subprocess.Popen([sys.executable, "-m", "app.cli", "run", str(toml), "--out", str(out)], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)  # fmt: skip
    seen = []
    try:
        wait_for(lambda: seen.append(proc.stdout.readline()) or "iteration 2/" in seen[-1], "iteration 2", proc)
        proc.send_signal(signal.SIGINT)
        stdout, stderr = proc.communicate(timeout=LIMIT_S)
    finally:
        proc.kill()
    assert proc.returncode == 130, stdout + stderr
    assert "Traceback" not in stderr
    data = json.loads(out.read_text())
    n = data["iterations"]
    assert data["complete"] is False and n >= 2 and len(data["error_mm"]) == len(data["strain"]) == n + 1
    assert data["message"].startswith("interrupted") and data["peak_strain"] is not None
    assert "interrupted" in stdout.splitlines()[-1] and '"complete": false' in stdout
    assert sorted(q.name for q in tmp_path.iterdir()) == ["far.toml", "r.json"]


EXPERIMENT = ["experiment", "--repeats", "1", "--plain-repeats", "0", "--sweep-repeats", "0", "--no-liver",
              "--no-triangulation", "--max-iterations", "2"]  # fmt: skip


def test_sigint_mid_experiment_then_resume(tmp_path):
    out = tmp_path / "exp"
    jsonl = out / "runs.jsonl"
    proc = subprocess.Popen([sys.executable, "-m", "app.cli", *EXPERIMENT, "--out-dir", str(out)], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)  # fmt: skip
    try:
        wait_for(lambda: jsonl.exists() and jsonl.read_text().count("\n") >= 1, "the first run in runs.jsonl", proc)
        proc.send_signal(signal.SIGINT)
        stdout, stderr = proc.communicate(timeout=LIMIT_S)
    finally:
        proc.kill()
    assert proc.returncode == 130, stdout + stderr
    assert "Traceback" not in stderr and "interrupted" in stdout.splitlines()[-1]
    finished = len(read_jsonl(jsonl))
    assert 1 <= finished < 4
    assert "INCOMPLETE" in (out / "README.md").read_text().splitlines()[0]
    assert not (out / "runs.json").exists()
    # the same command again is refused (nothing lost); with --resume only the missing runs run
    assert_one_line_error(cli(*EXPERIMENT, "--out-dir", str(out)), "--resume")
    p = cli(*EXPERIMENT, "--out-dir", str(out), "--resume")
    assert p.returncode == 0, p.stdout + p.stderr
    assert f"resuming: {finished} of 4 runs" in p.stdout
    assert p.stdout.count("patch_") == 4 - finished  # one log line per run that ran
    assert len(read_jsonl(jsonl)) == 4
    assert "INCOMPLETE" not in (out / "README.md").read_text()
    assert sum(len(v) for v in json.loads((out / "runs.json").read_text()).values()) == 4


def test_experiment_resume_takes_recorded_runs(tmp_path, monkeypatch):
    """--resume: runs whose key is in runs.jsonl are taken, the others run (no simulation: runs faked)."""
    import control.experiment as experiment
    from tests.test_control_experiment import _result

    ran = []

    def fake(name, log, config=None, **over):
        ran.append((name, over["seed"]))
        return _result(name, over["seed"], True, 3)

    monkeypatch.setattr(experiment, "_run", fake)
    p = experiment.Protocol(repeats=2, plain_repeats=0, rollout_sweep=[], sweep_repeats=0, liver=False,
                            triangulation=False)  # fmt: skip
    first = experiment.run_experiment(p, tmp_path, log=lambda s: None)
    assert first.complete and len(ran) == 8 and len(read_jsonl(tmp_path / "runs.jsonl")) == 8
    with pytest.raises(ValueError, match="--resume"):
        experiment.run_experiment(p, tmp_path, log=lambda s: None)
    ran.clear()
    p3 = experiment.Protocol(repeats=3, plain_repeats=0, rollout_sweep=[], sweep_repeats=0, liver=False,
                             triangulation=False)  # fmt: skip
    again = experiment.run_experiment(p3, tmp_path, log=lambda s: None, resume=True)
    assert again.resumed == 8 and sorted(ran) == [(f"patch_{i}", 2) for i in range(1, 5)]
    assert len(read_jsonl(tmp_path / "runs.jsonl")) == 12


# ---------------------------------------------------------------------------------------------- bad input
def _toml(tmp_path, body: str) -> str:
    path = tmp_path / "s.toml"
    path.write_text(body)
    return str(path)


PATCH = 'scene = "patch"\n[[grippers]]\npoint = [0.05, 0.0, 0.0]\n'
TARGET = "[[targets]]\npoint = [0.04, 0.0, 0.0]\ngoal_offset_mm = [-5.0, 0.0, 0.0]\n"


@pytest.mark.parametrize(
    "plant, words",
    [
        ("poisson_ratio = 0.4999999", ["plant.poisson_ratio", "(0, 0.49]"]),
        ("poisson_ratio = 0.5", ["plant.poisson_ratio", "(0, 0.49]"]),
        ("poisson_ratio = nan", ["plant.poisson_ratio", "not allowed"]),
        ("youngs_modulus = 1e300", ["plant.youngs_modulus", "[10, 100000000]"]),
        ("youngs_modulus = -5.0", ["plant.youngs_modulus", "out of range"]),
        ("youngs_modulus = inf", ["plant.youngs_modulus", "not allowed"]),
    ],
)
def test_bad_material_in_a_scenario(tmp_path, capsys, plant, words):
    assert_one_line_error(in_process(capsys, "run", _toml(tmp_path, PATCH + TARGET + f"[plant]\n{plant}\n"), "--out",
                              str(tmp_path / "r.json")), *words)  # fmt: skip
    assert not (tmp_path / "r.json").exists()


@pytest.mark.parametrize(
    "args, words",
    [
        (["--youngs-modulus", "nan"], ["--youngs-modulus", "finite"]),
        (["--youngs-modulus", "1e300"], ["--youngs-modulus", "[10, 1e+08]"]),
        (["--gripper-offset-mm", "1e300,0,0"], ["--gripper-offset-mm", "outside the workspace"]),
        (["--tolerance-mm", "0"], ["--tolerance-mm", "> 0"]),
    ],
)
def test_settle_refuses_bad_numbers(tmp_path, capsys, args, words):
    out = tmp_path / "s.npz"
    assert_one_line_error(in_process(capsys, "settle", "--out", str(out), *args), *words)
    assert not out.exists()


def test_limit_breaches_are_named_in_the_final_line(tmp_path, capsys):
    """Plain MPPI (no safety filter) against tiny limits: the closing line names both breaches."""
    body = PATCH + TARGET + '[controller]\nvariant = "plain"\n[safety]\nstrain_limit = 0.01\nforce_limit_n = 0.01\n'
    out = tmp_path / "r.json"
    scenario = _toml(tmp_path, body + "[run]\nmax_iterations = 3\ncheck_reach = false\n")  # runs: no reach check
    p = in_process(capsys, "run", scenario, "--out", str(out), "--quiet")
    last = p.stdout.strip().splitlines()[-1]
    assert p.returncode == 1 and "OVER THE SAFETY LIMITS: strain" in last and "gripper force" in last, last
    data = json.loads(out.read_text(), parse_constant=lambda c: pytest.fail(f"non-JSON token {c}"))
    assert data["complete"] is True and data["peak_strain"] > data["strain_limit"]


INFEASIBLE = {
    "target on a clamp": (TARGET.replace("0.04, 0.0", "0.05, 0.05"), "on a clamp"),
    "two targets one point": (TARGET + TARGET.replace("-5.0", "5.0"), "same point"),
    "two grippers one point": ("[[grippers]]\npoint = [0.05, 0.0, 0.0]\n" + TARGET, "holds no tissue"),
    "gripper on a clamp": (TARGET, "is on a clamp: a clamped point cannot be grasped"),
    "goal 10 m away": ("[[targets]]\npoint = [0.04, 0.0, 0.0]\ngoal = [10.0, 0.0, 0.0]\n", "outside the workspace"),
    "goal out of the plane": (TARGET.replace("-5.0, 0.0, 0.0", "0.0, 0.0, 5.0"), "out of the target's plane"),
}  # fmt: skip


@pytest.mark.parametrize("case", list(INFEASIBLE))
def test_infeasible_scenarios_are_refused(case):
    from control.runner import build_scenario
    from control.scenario import ScenarioError, parse_scenario

    if sys.version_info >= (3, 11):
        import tomllib
    else:  # pragma: no cover
        import tomli as tomllib
    body, words = INFEASIBLE[case]
    head = PATCH.replace("0.05, 0.0, 0.0", "0.05, 0.05, 0.0") if case == "gripper on a clamp" else PATCH
    with pytest.raises(ScenarioError, match=words.replace("(", r"\(").replace(")", r"\)")):
        build_scenario(parse_scenario(tomllib.loads(head + body)))


def test_shipped_scenarios_are_feasible():
    from control.runner import build_scenario
    from control.scenario import load_scenario, shipped_scenarios

    for path in shipped_scenarios():
        build_scenario(load_scenario(path))  # raises if refused


def test_shipped_liver_scenarios_are_feasible_on_the_fine_liver():
    """The CUDA experiment runs the liver scenarios on liver-fine / triangulation-fine: none may be refused there
    (checked on the unsettled plant: the rules that matter here do not depend on the sag)."""
    import dataclasses

    from control.runner import scenario_setup, scenario_targets
    from control.scenario import load_scenario
    from sim.scenes import fine_variant

    for name in ("liver_1", "liver_2", "liver_3", "liver_4", "triangulation"):
        sc = load_scenario(name)
        setup = scenario_setup(dataclasses.replace(sc, scene=fine_variant(sc.scene)))
        scenario_targets(setup, setup.settings.make_plant(setup.scene, settle=False))  # raises if refused


def test_device_cuda_without_gpu_is_a_message(tmp_path, capsys):
    import warp as wp

    if wp.is_cuda_available():
        pytest.skip("this machine has a CUDA GPU")
    out = str(tmp_path / "r.json")
    p = in_process(capsys, "run", "patch_1", "--device", "cuda", "--out", out)
    assert_one_line_error(p, "--device 'cuda'", "no CUDA GPU")
    toml = _toml(tmp_path, PATCH + TARGET + '[run]\ndevice = "cuda"\n')
    assert_one_line_error(in_process(capsys, "run", toml, "--out", out), "s.toml: run.device 'cuda'", "no CUDA GPU")
    p = in_process(capsys, "settle", "--out", str(tmp_path / "s.npz"), "--device", "cuda:1")
    assert_one_line_error(p, "no CUDA GPU")
    assert_one_line_error(in_process(capsys, "serve", "--device", "cuda", "--duration-s", "1"), "no CUDA GPU")
    assert_one_line_error(in_process(capsys, "serve", "--scenario", toml, "--duration-s", "1"), "no CUDA GPU")


@pytest.mark.parametrize(
    "args, words",
    [
        (["serve", "--port", "99999"], ["--port 99999", "1..65535"]),
        (["serve", "--port", "-1"], ["--port -1", "1..65535"]),
        (["run", "patch_1", "--rollouts", "abc"], ["--rollouts", "'abc' is not an integer"]),
        (["settle", "--out", "x.npz", "--tolerance-mm", "x"], ["--tolerance-mm", "'x' is not a number"]),
        (["bench", "--device", "tpu"], ["--device 'tpu' is not a device"]),
        (["run"], ["missing SCENARIO"]),
        (["run", "patch_1", "--bogus"], ["unrecognized argument '--bogus'"]),
        (["frobnicate"], ["unknown subcommand 'frobnicate'", "serve"]),
        (["bench", "--modes", "fast"], ["--modes 'fast'", "mppi, sim"]),
        (["run", "no_such_scenario"], ["does not exist", "patch_1"]),
        (["experiment", "--config", '{"rolouts": 3}'], ["--config", "allowed fields"]),
        (["experiment", "--repeats", "0"], ["--repeats"]),
    ],
)
def test_errors_are_one_line(capsys, args, words):
    assert_one_line_error(in_process(capsys, *args), *words)


def test_directory_named_toml(tmp_path, capsys):
    (tmp_path / "x.toml").mkdir()
    assert_one_line_error(in_process(capsys, "run", str(tmp_path / "x.toml")), "is a directory")


def test_help_marks_nothing_required_and_flags_read_well(capsys):
    top = in_process(capsys, "--help")
    assert top.returncode == 0 and "(required)" not in top.stdout and "default: serve" in top.stdout
    settle = in_process(capsys, "settle", "--help").stdout
    assert "--no-gravity" in settle and "--no-no-gravity" not in settle


def test_headless_subcommands_run_without_the_web_app_installed(tmp_path):
    """run, experiment and bench import only their own module: a machine without viser (a GPU box, a CI image)
    can still run the headless jobs, and serve says what is missing."""
    import os

    (tmp_path / "viser").mkdir()
    (tmp_path / "viser" / "__init__.py").write_text("raise ModuleNotFoundError('no viser here', name='viser')\n")
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(tmp_path), str(ROOT)])}
    for sub in ("run", "experiment", "bench", "settle"):
        p = cli(sub, "--help", env=env)
        assert p.returncode == 0 and f"tissue-mppi {sub}" in p.stdout, (sub, p.stderr[-500:])
    p = cli("serve", "--help", env=env)
    assert p.returncode == 2 and "needs the Python package 'viser'" in p.stderr and "Traceback" not in p.stderr


def test_debug_lets_the_exception_through(tmp_path):
    from app.cli import main
    from control.scenario import ScenarioError

    with pytest.raises(ScenarioError, match="does not exist"):  # a traceback, not the one-line message
        main(["run", str(tmp_path / "none.toml"), "--debug"])


# ---------------------------------------------------------------------------------------------- big meshes
BIG_MESH = """
import resource, sys, time
import numpy as np
import trimesh
from sim.io import load_mesh
s = trimesh.creation.icosphere(subdivisions=8, radius=0.05)  # 1,310,720 triangles
rec = np.zeros(len(s.faces), dtype=[("normal", "<f4", (3,)), ("corners", "<f4", (3, 3)), ("attr", "<u2")])
rec["corners"] = s.vertices[s.faces]
with open(sys.argv[1], "wb") as f:  # binary STL
    f.write(b"\\0" * 80 + np.uint32(len(rec)).tobytes())
    rec.tofile(f)
del s, rec
base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
t0 = time.perf_counter()
m = load_mesh(sys.argv[1])
print(len(m.tets), len(m.surface_faces), time.perf_counter() - t0,
      resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e3, base / 1e3)
"""


@pytest.mark.slow
def test_million_triangle_surface_is_simplified_in_bounded_memory(tmp_path):
    """A 1.3 M-triangle closed STL (the issue's 16 GB case) is simplified and tetrahedralised with a peak
    resident memory under 1.5 GB (measured 0.7 GB on the 2-core CPU), within the subprocess's time limit."""
    from sim.io import SIMPLIFY_TO

    p = subprocess.run([sys.executable, "-c", BIG_MESH, str(tmp_path / "big.stl")], cwd=ROOT, capture_output=True,
                       text=True, timeout=LIMIT_S)  # fmt: skip
    assert p.returncode == 0, p.stderr
    tets, faces, _seconds, peak_mb, _ = (float(x) for x in p.stdout.split())
    assert 500 <= tets <= 5000 and faces <= 1.05 * SIMPLIFY_TO
    assert peak_mb < 1500, peak_mb


def test_surface_over_the_limit_is_refused_before_reading(tmp_path, monkeypatch):
    import trimesh

    import sim.io as io
    from sim.mesh import MeshError

    path = tmp_path / "s.stl"
    trimesh.creation.icosphere(subdivisions=2, radius=0.05).export(path)  # 320 triangles, binary STL
    assert io.count_triangles(path) == 320
    monkeypatch.setattr(io, "MAX_SURFACE_TRIANGLES", 100)
    monkeypatch.setattr(io, "read_binary_stl", lambda *_: pytest.fail("read although over the limit"))
    with pytest.raises(MeshError, match="320 triangles: at most 100"):
        io.load_mesh(path)
