"""Sweep files: one TOML file describes a study (scenarios x varied settings x seeds x repeats), read into ``Sweep``.

Keys (top level, or inside each ``[[groups]]`` table, where they replace the top level's; ``set``, ``vary`` and
``config`` merge, the group's winning)::

    description = "..."                      # text for the report
    scenarios = ["patch_1", "my/case.toml"]  # shipped names or files (relative to this file's folder), or tables:
    [[scenarios]]                            #   { file = "..." }, or a task suite (control.user_tasks):
    suite = "up60"; scene = "liver"; seed = 0; count = 20; grasp = "scene"   # grasp: "scene" or "auto"
    seeds = [0, 1, 2]                        # run.seed of every run, or a range: { start = 0, count = 10 }
    repeats = 1                              # each run this many times (same inputs: timing, determinism)
    fine_scene = false                       # true, false or "cuda": the scene's fine mesh (liver -> liver-fine)
    [set]                                    # fixed settings: any SECTION.KEY of a scenario file (control/settings.py)
    run.max_iterations = 60
    [vary]                                   # varied settings, each a list or a range; every combination runs
    predictor.stiffness_scale = [0.5, 0.7, 1.0]
    controller.rollouts = { start = 16, stop = 64, step = 16 }   # or num = N (log = true: geometric)
    [config]                                 # MPPIConfig fields (SI), after everything else (tissue-mppi experiment)
    [[groups]]                               # parts of one study, each with a name and its own keys
    name = "patch"

Every key and value is checked as the scenario files' are (``control.scenario.check_setting``): an error names the
file, the key and what is allowed, in one line (``SweepError``).
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import sys
from dataclasses import dataclass, field
from pathlib import Path

from control.scenario import SCHEMA, ScenarioError, check_setting

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

SWEEP_DIR = Path(__file__).resolve().parent / "sweeps"
GROUP_KEYS = ("scenarios", "set", "vary", "seeds", "repeats", "fine_scene", "config")
TOP_KEYS = ("description", *GROUP_KEYS, "groups")
SUITE_KEYS = ("suite", "scene", "seed", "count", "grasp")
GRASPS = ("scene", "auto")
FINE_SCENE = (True, False, "cuda")
MAX_VALUES = 10_000  # values of one varied setting, seeds, repeats or tasks of a suite


class SweepError(ScenarioError):
    """A sweep file that cannot run; the message names the file, the key and what is allowed."""


@dataclass(frozen=True)
class ScenarioRef:
    """One entry of ``scenarios``: a scenario file or shipped name (``file``), or a task suite
    (``control.user_tasks.user_tasks(scene, count, seed, suite)``; ``grasp = "auto"`` selects each task's grasp)."""

    file: str = ""
    suite: str = ""
    scene: str = ""
    seed: int = 0
    count: int = 0
    grasp: str = "scene"


@dataclass(frozen=True)
class Group:
    """One part of a sweep. ``settings``: section -> key -> value (display units, as a scenario file gives them),
    fixed in every run; ``vary``: "section.key" -> its values in order; ``seeds``: None keeps each scenario's own."""

    name: str
    scenarios: tuple[ScenarioRef, ...]
    settings: dict = field(default_factory=dict)
    vary: dict = field(default_factory=dict)
    seeds: tuple[int, ...] | None = None
    repeats: int = 1
    fine_scene: bool | str = False
    config: dict = field(default_factory=dict)


@dataclass(frozen=True)
class Sweep:
    """A validated sweep file: its groups (one, named "", where the file has no ``[[groups]]``)."""

    path: str
    description: str
    groups: tuple[Group, ...]

    @property
    def varied(self) -> list[str]:
        """Every "section.key" some group varies, in the file's order."""
        return list(dict.fromkeys(k for g in self.groups for k in g.vary))

    @property
    def folder(self) -> Path:
        return Path(self.path).resolve().parent if self.path else Path.cwd()

    def replace_group(self, name: str, **changes) -> Sweep:
        """A copy with group ``name`` changed (``dataclasses.replace``), or left out where ``remove=True``."""
        groups = []
        for g in self.groups:
            if g.name != name:
                groups.append(g)
            elif changes.get("remove"):
                continue
            else:
                groups.append(dataclasses.replace(g, **changes))
        return dataclasses.replace(self, groups=tuple(groups))


# ------------------------------------------------------------------------------------------------ reading
def load_sweep(path: str | Path) -> Sweep:
    """Read and validate a sweep TOML file; a bare name (``paper_protocol``) means a shipped sweep."""
    p = Path(path)
    if not p.exists() and not p.suffix and (SWEEP_DIR / f"{p.name}.toml").exists():
        p = SWEEP_DIR / f"{p.name}.toml"
    if not p.is_file():
        shipped = ", ".join(sorted(q.stem for q in SWEEP_DIR.glob("*.toml")))
        what = "is a directory" if p.is_dir() else "does not exist"
        raise SweepError(f"sweep file {str(path)!r} {what} (shipped sweeps: {shipped})")
    try:
        data = tomllib.loads(p.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as e:
        raise SweepError(f"{p}: not valid TOML: {e}") from None
    except UnicodeDecodeError:
        raise SweepError(f"{p}: not a text file (a sweep is a UTF-8 TOML file)") from None
    return parse_sweep(data, str(p))


def parse_sweep(data: dict, path: str = "") -> Sweep:
    """Validate a sweep given as a dict (the parsed TOML); errors are prefixed with ``path``."""
    where = f"{path}: " if path else ""
    try:
        return _parse(data, path)
    except SweepError as e:
        raise SweepError(f"{where}{e}") from None


def _parse(data: dict, path: str) -> Sweep:
    _known(data, TOP_KEYS, "at the top level")
    description = data.get("description", "")
    if not isinstance(description, str):
        raise SweepError(f"description must be a string, got {description!r}")
    top = {k: data[k] for k in GROUP_KEYS if k in data}
    raw_groups = data.get("groups")
    if raw_groups is None:
        groups = (_group("", top, ""),)
    else:
        if not isinstance(raw_groups, list) or not raw_groups or not all(isinstance(g, dict) for g in raw_groups):
            raise SweepError('groups must be a non-empty array of tables ([[groups]] with name = "...")')
        groups = []
        for i, g in enumerate(raw_groups):
            _known(g, ("name", *GROUP_KEYS), f"in groups[{i}]")
            name = g.get("name")
            if not isinstance(name, str) or not name.strip():
                raise SweepError(f'groups[{i}] needs name = "..." (a non-empty string), got {name!r}')
            if any(name == other.name for other in groups):
                raise SweepError(f"groups[{i}].name = {name!r} is used twice; names must differ")
            merged = {**top, **{k: v for k, v in g.items() if k != "name"}}
            for table in ("set", "vary", "config"):
                if isinstance(top.get(table), dict) and isinstance(g.get(table), dict):
                    merged[table] = _deep_merge(top[table], g[table])
            groups.append(_group(name, merged, f"groups[{i}]."))
        groups = tuple(groups)
    return Sweep(path=path, description=description, groups=groups)


def _group(name: str, d: dict, at: str) -> Group:
    if "scenarios" not in d:
        raise SweepError(f'{at}scenarios is missing: give scenarios = ["patch_1", ...] (scenario files, shipped '
                         "names or suite tables)")  # fmt: skip
    settings = _settings(d.get("set", {}), f"{at}set")
    vary = _vary(d.get("vary", {}), f"{at}vary")
    for key in vary:
        section, k = key.split(".", 1)
        if k in settings.get(section, {}):
            raise SweepError(f"{at}set.{key} and {at}vary.{key}: a setting is either fixed or varied, not both")
    seeds = None if "seeds" not in d else _seeds(d["seeds"], f"{at}seeds")
    for label, given in (("set", "seed" in settings.get("run", {})), ("vary", "run.seed" in vary)):
        if given:
            raise SweepError(f"{at}{label}.run.seed: give the seeds as {at}seeds = [0, 1, ...] (or a range table)")
    repeats = d.get("repeats", 1)
    if not _is_int(repeats) or not 1 <= repeats <= MAX_VALUES:
        raise SweepError(f"{at}repeats = {repeats!r} is not allowed: must be an integer in [1, {MAX_VALUES}]")
    fine = d.get("fine_scene", False)
    if fine not in FINE_SCENE or (isinstance(fine, int) and not isinstance(fine, bool)):
        raise SweepError(f"{at}fine_scene = {fine!r} is not allowed: must be true, false or \"cuda\" (the fine mesh "
                         "where the run's device is CUDA)")  # fmt: skip
    scenarios = _scenarios(d["scenarios"], f"{at}scenarios")
    return Group(name=name, scenarios=scenarios, settings=settings, vary=vary, seeds=seeds, repeats=int(repeats),
                 fine_scene=fine, config=_config(d.get("config", {}), at))  # fmt: skip


# ------------------------------------------------------------------------------------------------ pieces
def _known(d: dict, allowed: tuple, where: str) -> None:
    for key in d:
        if key not in allowed:
            hint = difflib.get_close_matches(key, allowed, n=1)
            more = f"; did you mean {hint[0]!r}?" if hint else ""
            raise SweepError(f"unknown key {key!r} {where}{more} (allowed: {', '.join(allowed)})")


def _deep_merge(a: dict, b: dict) -> dict:
    out = dict(a)
    for k, v in b.items():
        out[k] = _deep_merge(out[k], v) if isinstance(out.get(k), dict) and isinstance(v, dict) else v
    return out


def _is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def setting_names(table, at: str) -> dict[str, object]:
    """``section.key`` -> value of a ``set`` / ``vary`` table written as nested tables (``[vary] predictor.x = ...``,
    TOML's dotted keys) or with quoted dotted keys (``"predictor.x" = ...``); unknown names refused with the
    nearest known one."""
    if not isinstance(table, dict):
        raise SweepError(f"{at} must be a table of SECTION.KEY = value, got {table!r}")
    out = {}
    for k, v in table.items():
        if "." in k:
            out[k] = v
        elif k in SCHEMA and isinstance(v, dict):
            for key, value in v.items():
                out[f"{k}.{key}"] = value
        else:
            out[k] = v
    for name in out:
        section, _, key = name.partition(".")
        if section not in SCHEMA or key not in SCHEMA[section]:
            raise SweepError(f"{at}.{name}: no such setting{_suggest(name)} (sections: {', '.join(SCHEMA)}; "
                             "`tissue-mppi run --help` lists the keys)")  # fmt: skip
    return out


def _suggest(name: str) -> str:
    """'; did you mean predictor.stiffness_scale?' for a misspelt or misplaced key, or ''."""
    every = [f"{s}.{k}" for s in SCHEMA for k in SCHEMA[s]]
    tail = name.rpartition(".")[2]
    close = [n for n in every if n.endswith(f".{tail}")] or difflib.get_close_matches(name, every, n=2, cutoff=0.75)
    return f"; did you mean {' or '.join(close)}?" if close else ""


def _check(name: str, value, at: str):
    section, key = name.split(".", 1)
    try:
        return check_setting(section, key, value)
    except ScenarioError as e:
        raise SweepError(f"{at}.{e}") from None


def _settings(table, at: str) -> dict:
    out: dict[str, dict] = {}
    for name, value in setting_names(table, at).items():
        section, key = name.split(".", 1)
        out.setdefault(section, {})[key] = _check(name, value, at)
    return out


def _vary(table, at: str) -> dict[str, tuple]:
    out = {}
    for name, spec in setting_names(table, at).items():
        values = value_range(spec, f"{at}.{name}") if isinstance(spec, dict) else spec
        if not isinstance(values, list) or not values:
            raise SweepError(f"{at}.{name} must be a non-empty list of values or a range table "
                             f"{{ start = a, stop = b, step = s }}, got {spec!r}")  # fmt: skip
        if len(values) > MAX_VALUES:
            raise SweepError(f"{at}.{name} has {len(values)} values; at most {MAX_VALUES}")
        kind = SCHEMA[name.split(".")[0]][name.split(".", 1)[1]].kind
        values = [float(v) if kind is float and _is_int(v) else v for v in values]
        checked = [_check(name, v, at) for v in values]
        dup = [v for i, v in enumerate(checked) if v in checked[:i]]
        if dup:
            raise SweepError(f"{at}.{name} lists {dup[0]!r} twice; every value once")
        out[name] = tuple(checked)
    return out


def value_range(spec: dict, at: str) -> list:
    """A range table as values: ``{start, stop, step}`` (stop included where a step lands on it), ``{start, stop,
    num}`` (num values, evenly spaced; ``log = true``: geometric) or ``{start, count, step = 1}``."""
    allowed = ("start", "stop", "step", "num", "count", "log")
    _known(spec, allowed, f"in the range {at}")
    forms = "{ start = a, stop = b, step = s }, { start = a, stop = b, num = n } or { start = a, count = n }"
    if "start" not in spec or sum(k in spec for k in ("num", "count")) + ("step" in spec and "stop" in spec) != 1:
        raise SweepError(f"{at}: a range is {forms}, got {spec!r}")
    nums = {k: v for k, v in spec.items() if k != "log"}
    if not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in nums.values()):
        raise SweepError(f"{at}: a range's start, stop, step, num and count are finite numbers, got {spec!r}")
    start, log = spec["start"], spec.get("log", False)
    if log not in (True, False):
        raise SweepError(f"{at}: log must be true or false, got {log!r}")
    ints = all(_is_int(spec.get(k, 0)) for k in ("start", "stop", "step")) and not log
    if "count" in spec or "num" in spec:
        n = spec.get("count", spec.get("num"))
        if not _is_int(n) or not 1 <= n <= MAX_VALUES:
            raise SweepError(f"{at}: count / num = {n!r} must be an integer in [1, {MAX_VALUES}]")
    if "count" in spec:
        step = spec.get("step", 1)
        values = [start + i * step for i in range(n)]
    elif "num" in spec:
        stop = spec.get("stop")
        if stop is None:
            raise SweepError(f"{at}: num needs stop")
        if log and (start <= 0 or stop <= 0):
            raise SweepError(f"{at}: log = true needs start and stop > 0")
        if n == 1:
            values = [start]
        elif log:
            values = [start * (stop / start) ** (i / (n - 1)) for i in range(n)]
        else:
            values = [start + (stop - start) * i / (n - 1) for i in range(n)]
        ints = ints and all(float(v).is_integer() for v in values)
    else:
        step, stop = spec["step"], spec["stop"]
        if step == 0 or (stop - start) * step < 0:
            raise SweepError(f"{at}: step = {step!r} never reaches stop = {stop!r} from start = {start!r}")
        n = int(math.floor((stop - start) / step + 1e-9)) + 1
        if n > MAX_VALUES:
            raise SweepError(f"{at}: the range has {n} values; at most {MAX_VALUES}")
        values = [start + i * step for i in range(n)]
    return [int(round(v)) if ints else _tidy(v) for v in values]


def _tidy(x: float) -> float:
    """0.30000000000000004 -> 0.3: 12 significant digits (a range's steps add rounding)."""
    return float(f"{x:.12g}")


def _seeds(spec, at: str) -> tuple[int, ...]:
    values = value_range(spec, at) if isinstance(spec, dict) else spec
    if not isinstance(values, list) or not values or not all(_is_int(s) and 0 <= s < 2**31 for s in values):
        raise SweepError(f"{at} must be a non-empty list of integers in [0, 2147483648) or a range table "
                         f"{{ start = 0, count = 10 }}, got {spec!r}")  # fmt: skip
    if len(set(values)) != len(values):
        raise SweepError(f"{at} lists a seed twice: {values}")
    return tuple(values)


def _scenarios(items, at: str) -> tuple[ScenarioRef, ...]:
    if not isinstance(items, list) or not items:
        raise SweepError(f"{at} must be a non-empty list of scenario files / shipped names or tables ({{ file = ... }} "
                         f"or {{ suite = ..., scene = ..., seed = ..., count = ... }}), got {items!r}")  # fmt: skip
    out = []
    for i, item in enumerate(items):
        here = f"{at}[{i}]"
        if isinstance(item, str) and item:
            out.append(ScenarioRef(file=item))
        elif isinstance(item, dict) and "file" in item:
            _known(item, ("file",), f"in {here} (a file entry)")
            if not isinstance(item["file"], str) or not item["file"]:
                raise SweepError(f"{here}.file must be a scenario file or shipped name, got {item['file']!r}")
            out.append(ScenarioRef(file=item["file"]))
        elif isinstance(item, dict) and "suite" in item:
            out.append(_suite(item, here))
        else:
            raise SweepError(f"{here} must be a scenario file or shipped name, {{ file = ... }} or a suite table "
                             f"{{ suite = ..., scene = ..., seed = ..., count = ... }}, got {item!r}")  # fmt: skip
    return tuple(out)


def _suite(item: dict, at: str) -> ScenarioRef:
    _known(item, SUITE_KEYS, f"in {at} (a task suite)")
    distributions = suite_distributions()
    suite = item["suite"]
    if suite not in distributions:
        raise SweepError(f"{at}.suite = {suite!r} is not allowed: must be one of {', '.join(distributions)}")
    scene = item.get("scene")
    if not isinstance(scene, str) or not scene:
        raise SweepError(f'{at} needs scene = "..." (a shipped scene, e.g. "liver"), got {scene!r}')
    seed, count, grasp = item.get("seed", 0), item.get("count"), item.get("grasp", "scene")
    if not _is_int(seed) or not 0 <= seed < 2**31:
        raise SweepError(f"{at}.seed = {seed!r} is not allowed: must be an integer in [0, 2147483648)")
    if not _is_int(count) or not 1 <= count <= MAX_VALUES:
        raise SweepError(f"{at}.count = {count!r} is not allowed: must be an integer in [1, {MAX_VALUES}]")
    if grasp not in GRASPS:
        raise SweepError(f"{at}.grasp = {grasp!r} is not allowed: must be one of {', '.join(GRASPS)} (the scene's "
                         "grasp, or grasp selection per task)")  # fmt: skip
    return ScenarioRef(suite=suite, scene=scene, seed=seed, count=count, grasp=grasp)


def suite_distributions() -> tuple[str, ...]:
    """The task suites ``control.user_tasks`` draws (its ``DISTRIBUTIONS``)."""
    try:
        from control.user_tasks import DISTRIBUTIONS
    except ImportError:
        raise SweepError("task suites need control/user_tasks.py, which this installation lacks") from None
    return tuple(DISTRIBUTIONS)


def _config(table, at: str) -> dict:
    from control.mppi import MPPIConfig

    if not isinstance(table, dict):
        raise SweepError(f"{at}config must be a table of MPPIConfig fields, got {table!r}")
    try:
        dataclasses.replace(MPPIConfig(), **table)
    except (TypeError, ValueError) as e:
        fields = ", ".join(sorted(f.name for f in dataclasses.fields(MPPIConfig)))
        raise SweepError(f"{at}config: {e}; allowed fields: {fields}") from None
    return dict(table)
