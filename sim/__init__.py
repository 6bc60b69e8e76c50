"""Batched XPBD soft-tissue simulator on NVIDIA Warp (knows tissue, nothing of control).

Public API: ``make_scene`` -> ``Scene``; ``Scene.build`` -> ``Model``; ``make_state`` /
``make_control``; ``XPBDSolver.step(state_in, state_out, control, dt)``; ``reset_worlds``; ``settle``.

Warp's kernel cache is set here, before Warp initialises: ``$TISSUE_MPPI_KERNEL_CACHE`` if set, else
``~/.cache/tissue-mppi/warp`` (Warp adds a version folder).
"""

from __future__ import annotations

import logging
import os
from pathlib import Path

import warp as wp

wp.config.log_level = logging.WARNING  # no init banner on every run
wp.config.kernel_cache_dir = os.environ.get(
    "TISSUE_MPPI_KERNEL_CACHE", str(Path.home() / ".cache" / "tissue-mppi" / "warp")
)

from sim.builder import Attachments, Grasp, build_model  # noqa: E402
from sim.mesh import MeshError, TetMesh  # noqa: E402
from sim.scenes import SCENE_NAMES, Scene, make_scene  # noqa: E402
from sim.solver import XPBDSolver, reset_worlds  # noqa: E402
from sim.types import Control, Model, State, make_control, make_state  # noqa: E402


def default_device() -> str:
    """``"cuda"`` when a CUDA device is present, else ``"cpu"``."""
    return "cuda" if wp.is_cuda_available() else "cpu"


__all__ = [
    "Attachments", "Control", "Grasp", "MeshError", "Model", "SCENE_NAMES", "Scene", "State", "TetMesh",
    "XPBDSolver", "build_model", "default_device", "make_control", "make_scene", "make_state", "reset_worlds",
]  # fmt: skip
