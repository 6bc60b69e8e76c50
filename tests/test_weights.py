"""The block-parallel importance weights (control/weights.py): the lanes' reductions give the one-lane result."""

from __future__ import annotations

import numpy as np
import pytest
import warp as wp

from control.weights import importance_weights


def _run(costs: np.ndarray, lanes: int, adaptive: int, skip: int) -> tuple[np.ndarray, np.ndarray]:
    cost = wp.array(costs.astype(np.float32), dtype=float, device="cpu")
    w = wp.zeros(len(costs), dtype=float, device="cpu")
    stats = wp.zeros(8, dtype=float, device="cpu")
    wp.launch_tiled(importance_weights, dim=[1], block_dim=lanes, inputs=[0.5, 12.0, adaptive, skip, cost],
                    outputs=[w, stats], device="cpu")  # fmt: skip
    return w.numpy(), stats.numpy()


@pytest.mark.parametrize("adaptive", [0, 1])
@pytest.mark.parametrize("lanes", [3, 8])
def test_lanes_give_the_one_lane_weights(cpu_blocks, lanes, adaptive):
    rng = np.random.default_rng(lanes + 10 * adaptive)
    costs = rng.gamma(2.0, 50.0, size=61)
    costs[[5, 17]] = [np.inf, np.nan]  # blown-up rollouts
    w1, s1 = _run(costs, 1, adaptive, skip=60)
    wn, sn = _run(costs, lanes, adaptive, skip=60)
    assert w1[60] == 0.0 and wn[60] == 0.0 and wn[5] == 0.0 and wn[17] == 0.0
    assert wn.sum() == pytest.approx(1.0, abs=1e-5)
    # only the summation order differs
    np.testing.assert_allclose(wn, w1, rtol=1e-4, atol=1e-7)
    np.testing.assert_allclose(sn[:6], s1[:6], rtol=1e-4)
    assert sn[4] == 2.0  # two non-finite costs (the skipped world is not counted)
