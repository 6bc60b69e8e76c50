"""The paper's experimental protocol (section V) as a dataclass: what ``tissue-mppi experiment`` runs, the shipped
scenarios it runs, and the paper's own numbers that its report sets beside ours."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

from sim.scenes import fine_variant

PATCH = ["patch_1", "patch_2", "patch_3", "patch_4"]
LIVER = ["liver_1", "liver_2", "liver_3", "liver_4"]
PAPER = {  # Section V of the paper (GPU, Unity-PhysX 5 / CRESSim)
    "patch_runs": "4 targets x 50", "patch_success": "100% (< 2.5 mm)", "patch_iterations": "64 (one run shown)",
    "patch_wall_s": "37.8 (one run shown)", "patch_t_iter_s": "0.59 (M = 300)",
    "sweep": {300: ("93%", 72, 0.59), 500: ("-", 65, 1.29), 700: ("-", 56, 2.25)},
    "liver": "35 mm -> 1.7 mm in about 130 s", "triangulation": "both < 2.5 mm after about 113 s",
}  # fmt: skip


@dataclass
class Protocol:
    """What to run. ``rollout_sweep`` values replace M (same everything else). ``config``: ``MPPIConfig`` fields
    (SI units) replaced in every run after the device's defaults and the scenario's settings. ``settings``: scenario
    settings (section -> key -> value, as a scenario file gives them: ``--set``) replaced in every scenario before
    the protocol's own (seed, device, variant, M of the sweep, iterations of the patch runs)."""

    repeats: int = 10
    device: str = "cpu"
    max_iterations: int = 100
    plain_repeats: int = 3
    rollout_sweep: list[int] = field(default_factory=lambda: [16, 32, 64])
    sweep_repeats: int = 2
    liver: bool = True
    liver_plain: bool = True
    triangulation: bool = True
    config: dict = field(default_factory=dict)
    liver_repeats: int = 1  # seeds per liver configuration and for the triangulation
    fine_liver: bool | None = None  # the liver scenarios on liver-fine / triangulation-fine (None: on CUDA)
    settings: dict = field(default_factory=dict)

    @property
    def liver_scene_variant(self) -> Callable[[str], str]:
        """Maps a scenario's scene to the one this protocol runs it on (the fine liver is the CUDA default)."""
        fine = self.fine_liver if self.fine_liver is not None else str(self.device).startswith("cuda")
        return fine_variant if fine else (lambda name: name)
