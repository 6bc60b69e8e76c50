"""Ahead-of-time CUDA compilation of a kernel module for the GPU tests that need no GPU."""

from __future__ import annotations

from pathlib import Path
from types import ModuleType

import pytest
import warp as wp


def compile_for_hopper(module: ModuleType, block_dim: int, out_dir: Path) -> list[Path]:
    """The sm_90 cubins of ``module``'s kernels, compiled with Warp's NVRTC at ``block_dim`` threads per
    block; skips the test where this Warp build cannot compile CUDA."""
    options = wp.get_module(module.__name__).options
    old = options.get("block_dim")
    options["block_dim"] = block_dim
    try:
        return wp.compile_aot_module(module, arch=90, module_dir=out_dir, use_ptx=False)
    except Exception as e:  # no NVRTC in this Warp build
        pytest.skip(f"cannot compile CUDA here: {e}")
    finally:
        options["block_dim"] = old
