"""Try each bad input and fault of docs/reliability.md as a user would, and print the table's rows.

    python docs/reliability_cases.py > /tmp/rows.md      # about 5 minutes on the 2-core CPU
    python docs/reliability_cases.py --from 68           # the rows from 68 on

Each case runs ``python -m app.cli ...`` in a scratch folder and reports the exit status and the last line
the user sees (stderr if there is any, else stdout). Nothing here is a test: tests/test_reliability.py is.
"""

from __future__ import annotations

import json
import resource
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PATCH = 'scene = "patch"\n[[grippers]]\npoint = [0.05, 0.0, 0.0]\n'
TARGET = "[[targets]]\npoint = [0.04, 0.0, 0.0]\ngoal_offset_mm = [-5.0, 0.0, 0.0]\n"
FAR = (
    PATCH
    + TARGET.replace("-5.0", "-40.0")
    + "[controller]\nrollouts = 8\nhorizon = 2\n[run]\nmax_iterations = 100000\n"
)
FIVE = "[run]\nmax_iterations = 5\n"
PLAIN = '[controller]\nvariant = "plain"\n'
EXPERIMENT = ["experiment", "--repeats", "1", "--plain-repeats", "0", "--sweep-repeats", "0", "--no-liver",
              "--no-triangulation", "--max-iterations", "2"]  # fmt: skip


def toml(d: Path, name: str, body: str) -> str:
    (d / name).write_text(body)
    return str(d / name)


def run(args, d: Path, preexec=None, timeout=900, env=None):
    env = {**_env(), "COLUMNS": "200", **(env or {})}
    p = subprocess.run([sys.executable, "-m", "app.cli", *args], cwd=d, capture_output=True, text=True,
                       timeout=timeout, preexec_fn=preexec, env=env)  # fmt: skip
    return p.returncode, p.stdout, p.stderr


def _env():
    import os

    return {**os.environ, "PYTHONPATH": str(ROOT)}


def sigint(args, d: Path, ready):
    """Start ``args``, wait until ``ready(line or None)`` says so, send SIGINT, return what the user gets."""
    proc = subprocess.Popen([sys.executable, "-m", "app.cli", *args], cwd=d, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=_env())  # fmt: skip
    while not ready(proc.stdout.readline()):
        if proc.poll() is not None:
            break
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=600)
    return proc.returncode, out, err


def fsize_limit(n: int):
    def f():
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (n, n))

    return f


def big_stl(path: Path) -> None:
    import numpy as np
    import trimesh

    s = trimesh.creation.icosphere(subdivisions=8, radius=0.05)
    rec = np.zeros(len(s.faces), dtype=[("n", "<f4", (3,)), ("v", "<f4", (3, 3)), ("a", "<u2")])
    rec["v"] = s.vertices[s.faces]
    with open(path, "wb") as f:
        f.write(b"\0" * 80 + np.uint32(len(rec)).tobytes())
        rec.tofile(f)


def cases(d: Path):
    """(label, thunk) pairs; each thunk returns (status, stdout, stderr)."""
    (d / "good.json").write_text('{"good": true}')
    (d / "adir").mkdir()
    (d / "x.toml").mkdir()
    (d / "afile").write_text("x")
    (d / "bin.toml").write_bytes(bytes(range(256)))
    (d / "empty.stl").write_text("")
    (d / "open.obj").write_text("v 0 0 0\nv 0.05 0 0\nv 0 0.05 0\nf 1 2 3\n")
    (d / "mm.obj").write_text("v 0 0 0\nv 50 0 0\nv 0 50 0\nv 0 0 50\nf 1 3 2\nf 1 2 4\nf 1 4 3\nf 2 3 4\n")
    big_stl(d / "big.stl")
    t = lambda name, body: toml(d, name, body)
    return [
        ("`run --out good.json` under `ulimit -f 1` (an older good.json there)",
         lambda: run(["run", "patch_1", "--max-iterations", "2", "--out", "good.json"], d, fsize_limit(1024))),
        ("  ... and good.json afterwards", lambda: (0, (d / "good.json").read_text(), "")),
        ("`run --out adir` (a directory)", lambda: run(["run", "patch_1", "--out", "adir"], d)),
        ("`run --out r.txt`", lambda: run(["run", "patch_1", "--out", "r.txt"], d)),
        ("`settle --out /proc/x.npz`", lambda: run(["settle", "--out", "/proc/x.npz"], d)),
        ("`settle --out out/noext`", lambda: run(["settle", "--out", "out/noext", "--max-steps", "5"], d)),
        ("`demo patch_1 --html /proc/x.html`", lambda: run(["demo", "patch_1", "--html", "/proc/x.html"], d)),
        ("`serve --record adir`", lambda: run(["serve", "--record", "adir", "--duration-s", "1"], d)),
        ("SIGINT to `run` after 2 iterations (an older r.json there)",
         lambda: ((d / "r.json").write_text('{"complete": true}'),
                  sigint(["run", t("far.toml", FAR), "--out", "r.json"], d, lambda s: "iteration 2/" in s))[1]),
        ("  ... and r.json afterwards", lambda: (0, json.dumps({k: v for k, v in json.loads(
            (d / "r.json").read_text()).items() if k in ("complete", "message", "iterations")}), "")),
        ("SIGINT to `experiment` after its first run", lambda: sigint([*EXPERIMENT, "--out-dir", "exp"], d,
                                                                      lambda s: s.startswith("patch_1"))),
        ("  ... the same `experiment` again", lambda: run([*EXPERIMENT, "--out-dir", "exp"], d)),
        ("  ... with `--resume`", lambda: run([*EXPERIMENT, "--out-dir", "exp", "--resume"], d)),
        ("`experiment` with no `--out-dir`", lambda: (0, next(ln for ln in run(["experiment", "--help"], d)[1]
                                                              .splitlines() if "--out-dir" in ln), "")),
        ("`experiment --out-dir afile` (a file)", lambda: run([*EXPERIMENT, "--out-dir", "afile"], d)),
        ("`settle --youngs-modulus nan`", lambda: run(["settle", "--out", "s.npz", "--youngs-modulus", "nan"], d)),
        ("`settle --youngs-modulus 1e300`", lambda: run(["settle", "--out", "s.npz", "--youngs-modulus", "1e300"], d)),
        ("`poisson_ratio = 0.4999999` in a scenario",
         lambda: run(["run", t("nu.toml", PATCH + TARGET + "[plant]\npoisson_ratio = 0.4999999\n")], d)),
        ("`youngs_modulus = 1e300` in a scenario",
         lambda: run(["run", t("e.toml", PATCH + TARGET + "[plant]\nyoungs_modulus = 1e300\n")], d)),
        ("`poisson_ratio = nan` in a scenario",
         lambda: run(["run", t("nan.toml", PATCH + TARGET + "[plant]\npoisson_ratio = nan\n")], d)),
        ("plain MPPI (no safety filter), `strain_limit = 0.01`, 5 iterations",
         lambda: run(["run", t("s.toml", PATCH + TARGET + PLAIN + "[safety]\nstrain_limit = 0.01\n" + FIVE)], d)),
        ("plain MPPI (no safety filter), `force_limit_n = 0.01`, 5 iterations",
         lambda: run(["run", t("f.toml", PATCH + TARGET + PLAIN + "[safety]\nforce_limit_n = 0.01\n" + FIVE)], d)),
        ("improved MPPI (the default), `strain_limit = 0.01`, 5 iterations",
         lambda: run(["run", t("i.toml", PATCH + TARGET + "[safety]\nstrain_limit = 0.01\n" + FIVE)], d)),
        ("`run --device cuda` (no GPU)", lambda: run(["run", "patch_1", "--device", "cuda"], d)),
        ("`settle --device cuda:1` (no GPU)", lambda: run(["settle", "--out", "s.npz", "--device", "cuda:1"], d)),
        ("`serve --device cuda` (no GPU)", lambda: run(["serve", "--device", "cuda"], d)),
        ('`device = "cuda"` in a scenario (no GPU)',
         lambda: run(["run", t("cuda.toml", PATCH + TARGET + '[run]\ndevice = "cuda"\n')], d)),
        ('`serve --scenario` with `device = "cuda"` (no GPU)', lambda: run(["serve", "--scenario", "cuda.toml"], d)),
        ("`run x.toml` (a directory)", lambda: run(["run", "x.toml"], d)),
        ("`run bin.toml` (binary garbage)", lambda: run(["run", "bin.toml"], d)),
        ("`run` a TOML syntax error", lambda: run(["run", t("bad.toml", "scene = \n")], d)),
        ("`run` an unknown key",
         lambda: run(["run", t("key.toml", PATCH + TARGET + "[controller]\nrolouts = 3\n")], d)),
        ("`run` a scenario with no targets", lambda: run(["run", t("none.toml", PATCH)], d)),
        ("`run no_such`", lambda: run(["run", "no_such"], d)),
        ("`serve --port 99999`", lambda: run(["serve", "--port", "99999"], d)),
        ("`serve --port -1`", lambda: run(["serve", "--port", "-1"], d)),
        ("`serve --scene kidney`", lambda: run(["serve", "--scene", "kidney"], d)),
        ("`settle --gripper-offset-mm 1e300,0,0`",
         lambda: run(["settle", "--out", "s.npz", "--gripper-offset-mm", "1e300,0,0"], d)),
        ("`settle --gripper-offset-mm 1,2`",
         lambda: run(["settle", "--out", "s.npz", "--gripper-offset-mm", "1,2"], d)),
        ("`settle` two offsets for one gripper", lambda: run(["settle", "--out", "s.npz", "--gripper-offset-mm",
                                                              "1,0,0", "--gripper-offset-mm", "1,0,0"], d)),
        ("`settle --tolerance-mm 0`", lambda: run(["settle", "--out", "s.npz", "--tolerance-mm", "0"], d)),
        ("a target on a clamped vertex",
         lambda: run(["run", t("c.toml", PATCH + TARGET.replace("0.04, 0.0", "0.05, 0.05"))], d)),
        ("two targets on one point, different goals",
         lambda: run(["run", t("tt.toml", PATCH + TARGET + TARGET.replace("-5.0", "5.0"))], d)),
        ("two grippers at one point",
         lambda: run(["run", t("gg.toml", PATCH + "[[grippers]]\npoint = [0.05, 0.0, 0.0]\n" + TARGET)], d)),
        ("a gripper on a clamp",
         lambda: run(["run", t("gc.toml", PATCH.replace("0.05, 0.0, 0.0", "0.05, 0.05, 0.0") + TARGET)], d)),
        ("a goal 10 m away",
         lambda: run(["run", t("10m.toml", PATCH + TARGET.replace("goal_offset_mm = [-5.0, 0.0, 0.0]",
                                                                   "goal = [10.0, 0.0, 0.0]"))], d)),
        ("a goal 5 mm out of the patch's plane",
         lambda: run(["run", t("z.toml", PATCH + TARGET.replace("-5.0, 0.0, 0.0", "0.0, 0.0, 5.0"))], d)),
        ("a gripper 50 mm from the tissue",
         lambda: run(["run", t("gf.toml", PATCH.replace("0.05, 0.0, 0.0", "0.1, 0.0, 0.0") + TARGET)], d)),
        ("`targets.vertex = 999999`",
         lambda: run(["run", t("v.toml", PATCH + "[[targets]]\nvertex = 999999\ngoal_offset_mm = [1.0, 0, 0]\n")], d)),
        ("`settle --scene big.stl` (1,310,720 triangles)",
         lambda: run(["settle", "--scene", "big.stl", "--out", "big.npz", "--max-steps", "3"], d)),
        ("`settle --scene empty.stl`", lambda: run(["settle", "--scene", "empty.stl", "--out", "s.npz"], d)),
        ("`settle --scene open.obj` (one triangle)",
         lambda: run(["settle", "--scene", "open.obj", "--out", "s.npz"], d)),
        ("`settle --scene mm.obj` (a tet 50 units across)",
         lambda: run(["settle", "--scene", "mm.obj", "--out", "s.npz"], d)),
        ("`settle --scene none.stl`", lambda: run(["settle", "--scene", "none.stl", "--out", "s.npz"], d)),
        ("`run patch_1 --rollouts abc`", lambda: run(["run", "patch_1", "--rollouts", "abc"], d)),
        ("`run patch_1 --rollouts 1`", lambda: run(["run", "patch_1", "--rollouts", "1"], d)),
        ("`run patch_1 --max-iterations 0`", lambda: run(["run", "patch_1", "--max-iterations", "0"], d)),
        ("`run patch_1 --seed -1`", lambda: run(["run", "patch_1", "--seed", "-1"], d)),
        ("`run patch_1 --bogus`", lambda: run(["run", "patch_1", "--bogus"], d)),
        ("`run` (no scenario)", lambda: run(["run"], d)),
        ("`frobnicate` (no such subcommand)", lambda: run(["frobnicate"], d)),
        ("`experiment --config '{\"rolouts\": 3}'`", lambda: run(["experiment", "--config", '{"rolouts": 3}'], d)),
        ("`experiment --repeats 0`", lambda: run(["experiment", "--repeats", "0"], d)),
        ("`bench --modes fast`", lambda: run(["bench", "--modes", "fast"], d)),
        ("`--help`: the subcommand marked (required)?",
         lambda: (0, "yes" if "(required)" in run(["--help"], d)[1] else "no; it says '(default: serve)'", "")),
        ("`settle --help`: `--no-no-gravity`?",
         lambda: (0, next(ln.strip() for ln in run(["settle", "--help"], d)[1].splitlines() if "gravity," in ln), "")),
        ("`run no_such --debug`", lambda: run(["run", "no_such", "--debug"], d)),
        ("`run patch_1 --set controller.rollouts=1`",
         lambda: run(["run", "patch_1", "--set", "controller.rollouts=1"], d)),
        ("`run patch_1 --set controller.noise_std_mm=abc`",
         lambda: run(["run", "patch_1", "--set", "controller.noise_std_mm=abc"], d)),
        ("`run patch_1 --set rollouts=64`", lambda: run(["run", "patch_1", "--set", "rollouts=64"], d)),
        ("`run patch_1 --set controller.rolouts=64`",
         lambda: run(["run", "patch_1", "--set", "controller.rolouts=64"], d)),
        ("`experiment --set run.seed=3`", lambda: run(["experiment", "--set", "run.seed=3"], d)),
        ("`serve --set run.device=cuda`", lambda: run(["serve", "--set", "run.device=cuda"], d)),
        ("`serve` where viser is not installed", lambda: without_viser(["serve"], d)),
        ("`experiment --help` where viser is not installed", lambda: without_viser(["experiment", "--help"], d)),
    ]  # fmt: skip


def without_viser(args, d: Path):
    """``args`` with an importable ``viser`` that fails as a missing package would (a GPU box, a slim image)."""
    stub = d / "noviser" / "viser"
    stub.mkdir(parents=True, exist_ok=True)
    (stub / "__init__.py").write_text("raise ModuleNotFoundError('no viser here', name='viser')\n")
    return run(args, d, timeout=600, env={"PYTHONPATH": f"{stub.parent}:{ROOT}"})


def shown(status: int, out: str, err: str) -> str:
    text = out if status == 130 else (err or out)  # Ctrl-C: the closing line is on stdout
    lines = [ln for ln in text.splitlines() if ln.strip() and not ln.startswith("Warp ")]
    if "Traceback" in err:
        return f"exit {status}: traceback ({len(err.splitlines())} lines) ending `{lines[-1][:160]}`"
    last = lines[-1].strip("│ ") if lines else "(nothing)"
    last = last if len(last) <= 400 else last[:397] + "..."
    return f"exit {status}: {last}".replace("|", "\\|")


def main() -> None:
    first = int(sys.argv[sys.argv.index("--from") + 1]) if "--from" in sys.argv else 1  # rows from this one on
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        print("| # | input or fault | what the user gets now |\n|---|---|---|")
        for i, (label, thunk) in enumerate(cases(d), 1):
            if i < first:
                continue
            t0 = time.perf_counter()
            try:
                text = shown(*thunk())
            except Exception as e:  # a case that could not be tried: say so in the table
                text = f"(not tried: {type(e).__name__}: {e})"
            print(f"| {i} | {label} | {text} |", flush=True)
            print(f"{i} {time.perf_counter() - t0:.1f} s", file=sys.stderr, flush=True)


if __name__ == "__main__":
    main()
