"""sm_90 resources of the fused step kernels, compiled on this machine (no GPU): registers, SASS instructions,
shared memory per block, and the worlds an H100 / H200 (132 SMs) holds at once for each lanes-per-world choice.

    python -m bench.fused_sass --scene liver --block-dims 64 128 256
    python -m bench.fused_sass --fine 0.009 --block-dims 128 256     # a block of ~6-10 k tets (paper-scale world)

Warp's NVRTC compiles the cubins (``wp.compile_aot_module``, arch 90); registers and the static shared size come
from the cubin's ``.nv.info`` (``bench.cubin_resources``); instructions are counted with ``cuobjdump -sass`` when
it is on PATH or in the ``nvidia-cuda-cuobjdump`` wheel (else left out). Occupancy per SM on Hopper: 65536
registers (allocated per warp in units of 256), 2048 threads, 32 blocks, 228 kB of shared memory (227 kB per
block); worlds resident = blocks per SM x 132. Counted, not timed: the GPU call times them.
"""

from __future__ import annotations

import argparse
import re
import shutil
import subprocess
import tempfile
from pathlib import Path

import numpy as np
import warp as wp

from bench.cubin_resources import kernel_resources
from sim.warp_setup import configure_warp

SMS = 132  # H100 SXM / H200
REGS_PER_SM, THREADS_PER_SM, BLOCKS_PER_SM, SMEM_PER_SM, SMEM_RESERVED = 65536, 2048, 32, 233472, 1024


def cuobjdump() -> str | None:
    """Path of cuobjdump (PATH, or the nvidia-cuda-cuobjdump wheel), or None."""
    found = shutil.which("cuobjdump")
    if found:
        return found
    try:
        import nvidia

        for root in nvidia.__path__:
            for p in Path(root).glob("*/bin/cuobjdump"):
                return str(p)
    except ImportError:
        pass
    return None


def sass_counts(cubin: Path) -> dict[str, int]:
    """{kernel: SASS instruction count} of a cubin (``cuobjdump -sass``), {} without cuobjdump."""
    tool = cuobjdump()
    if tool is None:
        return {}
    text = subprocess.run([tool, "-sass", str(cubin)], capture_output=True, text=True, check=False).stdout
    counts: dict[str, int] = {}
    name = None
    for line in text.splitlines():
        m = re.match(r"\s*Function : (\S+)", line)
        if m:
            name = m.group(1)
            counts[name] = 0
        elif name and re.match(r"\s*/\*[0-9a-f]{4,}\*/\s+\S", line):
            counts[name] += 1
    return counts


def blocks_per_sm(registers: int, lanes: int, shared_bytes: int) -> int:
    """Resident blocks per Hopper SM for a kernel of ``registers`` per thread, ``lanes`` threads and
    ``shared_bytes`` of shared memory per block."""
    warps = -(-lanes // 32)
    regs_per_warp = -(-registers * 32 // 256) * 256
    by_regs = REGS_PER_SM // (regs_per_warp * warps) if registers else BLOCKS_PER_SM
    by_threads = THREADS_PER_SM // (warps * 32)
    by_smem = SMEM_PER_SM // (shared_bytes + SMEM_RESERVED) if shared_bytes else BLOCKS_PER_SM
    return int(min(by_regs, by_threads, by_smem, BLOCKS_PER_SM))


def compile_kernel(kernel, block_dim: int, out: Path) -> list[Path]:
    module = kernel.module
    old = module.options.get("block_dim")
    module.options["block_dim"] = block_dim
    try:
        return wp.compile_aot_module(module, arch=90, module_dir=out, use_ptx=False)
    finally:
        module.options["block_dim"] = old


def fine_model(cell: float):
    """A 24 x 12 x 6 cm block on a ``cell`` grid, liver material (tests/test_gpu_path.py's fine world)."""
    from sim.builder import build_model
    from sim.mesh import grid_tet_mesh

    counts = (round(0.24 / cell), round(0.12 / cell), round(0.06 / cell))
    nodes, tets = grid_tet_mesh(counts, [0.0, -0.06, 0.0], [0.24, 0.06, 0.06])
    return build_model(nodes, tets, youngs_modulus=5e3, poisson_ratio=0.45, density=1060.0,
                       fixed=np.flatnonzero(nodes[:, 0] < 1e-9), device="cpu")  # fmt: skip


def plan(model, registers: int, rollouts: list[int], caps=(None, 64, 96, 128, 192, 256), shared_bytes: int = 0):
    """Print, for each colour cap of the predictor's DSATUR colouring, the colours it takes, the lanes per world
    (the largest colour rounded up to a warp), the worlds resident on 132 SMs, and for each M the critical path
    in colour phases per sweep: waves x colours, waves = ceil(M / resident). A first-order model (it leaves out
    that a phase takes longer on a fuller SM, as measured on the coarse liver: docs/gpu.md), to choose
    the candidates the GPU call times."""
    from sim.mesh import colour_constraints

    tets = np.asarray(model.tets_np)
    att = np.zeros((0, 8), int)
    if model.attach_nodes_a.shape[0]:
        att = np.hstack([model.attach_nodes_a.numpy(), model.attach_nodes_b.numpy()])
    print(
        f"\ncolour cap plan ({registers} registers per thread, {shared_bytes} B shared per block; "
        "phases = waves x colours per sweep)"
    )
    print(
        "| cap | colours | largest | lanes | blocks / SM | resident | " + " | ".join(f"M={m}" for m in rollouts) + " |"
    )
    print("|---|---|---|---|---|---|" + "---|" * len(rollouts))
    for cap in caps:
        _, t_off, _, a_off = colour_constraints(tets, att, "dsatur", cap)
        sizes = np.diff(t_off) + np.diff(a_off)
        lanes = int(min(1024, max(32, -(-int(sizes.max()) // 32) * 32)))
        b = blocks_per_sm(registers, lanes, shared_bytes)
        res = b * SMS
        cells = [str(-(-m // res) * len(sizes)) if res else "-" for m in rollouts]
        print(
            f"| {cap or 'none'} | {len(sizes)} | {sizes.max()} | {lanes} | {b} | {res} | " + " | ".join(cells) + " |",
            flush=True,
        )


def main(argv: list[str] | None = None) -> int:
    configure_warp()
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--scene", default="liver", help="a scene name (sim.make_scene), ignored with --fine")
    p.add_argument("--fine", type=float, default=None, help="a block on this grid spacing (m) instead of a scene")
    p.add_argument("--block-dims", nargs="+", type=int, default=[64, 128, 256])
    p.add_argument("--fast-math", action=argparse.BooleanOptionalAction, default=True)
    p.add_argument("--max-registers", nargs="*", type=int, default=[], help="also these register caps (static shared)")
    p.add_argument("--plan", nargs="*", type=int, default=None, metavar="M",
                   help="also print the colour cap plan for these M (default 2 300 700 4096)")  # fmt: skip
    a = p.parse_args(argv)
    from sim import solver_gpu as sg
    from sim.scenes import make_scene

    model = fine_model(a.fine) if a.fine else make_scene(a.scene).build("cpu")
    need_all = sg.shared_bytes_needed(model)
    need_x = sg.shared_bytes_needed(model, multipliers=False)
    label = f"block {a.fine * 1e3:.0f} mm grid" if a.fine else a.scene
    print(
        f"{label}: {model.num_nodes} nodes, {model.num_tets} tets; shared bytes for positions {need_x}, with "
        f"multipliers {need_all} (static buffer {sg.SHARED_NODE_CAPACITY * 12}, Hopper at most 232448 per block)"
    )
    variants = [("global", False, None, 0)]
    if sg.fits_shared(model):
        static = sg.SHARED_NODE_CAPACITY * 12
        variants.append((f"static shared ({'x + lambda' if need_all <= static else 'x'})", True, None, static))
    variants += [("dynamic shared x", True, need_x, need_x), ("dynamic shared x + lambda", True, need_all, need_all)]
    variants = [(n, sh, nb, sm, None) for n, sh, nb, sm in variants]
    for r in a.max_registers:
        variants.append((f"dynamic shared x, @{r} registers", True, need_x, need_x, r))
    print("| kernel | lanes | registers | frame B | SASS instructions | shared B | blocks / SM | worlds resident |")
    print("|---|---|---|---|---|---|---|---|")
    registers = 0  # of the first kernel compiled, for the plan
    with tempfile.TemporaryDirectory() as tmp:
        for name, shared, nbytes, smem, regcap in variants:
            kernel = sg.fused_kernel(shared, a.fast_math, regcap, nbytes)
            for bd in a.block_dims:
                out = Path(tmp) / f"{kernel.key}_{bd}"
                try:
                    cubins = compile_kernel(kernel, bd, out)
                except Exception as e:  # no NVRTC in this Warp build
                    print(f"| {name} | {bd} | cannot compile here: {e} |")
                    return 1
                res, sass = {}, {}
                for c in cubins:
                    res.update(kernel_resources(c))
                    sass.update(sass_counts(c))
                key = next((k for k in res if kernel.key in k and k.endswith("forward")), None)
                r = res.get(key, {})
                regs = r.get("registers", 0)
                n = sass.get(key, "-")
                b = blocks_per_sm(regs, bd, smem)
                print(
                    f"| {name} | {bd} | {regs} | {r.get('frame_bytes', '?')} | {n} | {smem} | {b} | {b * SMS} |",
                    flush=True,
                )
                registers = registers or regs
    if a.plan is not None:
        plan(model, registers, a.plan or [2, 300, 700, 4096])
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
