"""World-parallel CPU launches (sim/cpu_threads.py): the same worlds bit for bit with any number of threads."""

from __future__ import annotations

import numpy as np
import pytest
import warp as wp

import sim.cpu_threads as ct
from sim.peaks import WorldPeaks
from sim.scenes import make_scene
from sim.solver import XPBDSolver
from sim.types import Control, make_state


def test_world_chunks_cover_the_worlds_evenly():
    for W in (1, 2, 5, 64, 301):
        for n in (1, 2, 3, 8):
            chunks = ct.world_chunks(W, n)
            assert chunks[0][0] == 0 and chunks[-1][1] == W
            assert all(a[1] == b[0] for a, b in zip(chunks[:-1], chunks[1:], strict=True))
            sizes = [w1 - w0 for w0, w1 in chunks]
            assert len(chunks) == min(n, W) and min(sizes) >= 1 and max(sizes) - min(sizes) <= 1


def _stepped(model, W: int, threads: int, monkeypatch, steps: int = 3) -> np.ndarray:
    monkeypatch.setenv(ct.ENV, str(threads))
    st = make_state(model, W)
    x0 = st.positions.numpy()  # each world starts a little differently, and is pulled differently
    st.positions.assign((x0 + np.random.default_rng(2).normal(0.0, 2e-4, x0.shape)).astype(np.float32))
    g0 = st.gripper_positions.numpy()
    g = (g0 + np.random.default_rng(1).normal(0.0, 0.003, g0.shape)).astype(np.float32)  # a different pull per world
    ctrl = Control(wp.array(g, dtype=wp.vec3, device="cpu"))
    solver = XPBDSolver(model, substeps=2, iterations=2)
    for _ in range(steps):  # the first step runs in one piece (the module's load), the others split
        solver.step(st, st, ctrl, 0.1)
    return st.positions.numpy()


@pytest.mark.parametrize("scene", ["liver", "triangulation", "no grippers"])
def test_serial_step_split_among_threads_is_the_one_piece_step(scene, monkeypatch):
    base = make_scene("liver" if scene == "no grippers" else scene)
    model = (base.with_grippers(np.zeros((0, 3))) if scene == "no grippers" else base).build("cpu")
    one = _stepped(model, 5, 1, monkeypatch)
    assert np.abs(one - one[:1]).max() > 1e-5  # the worlds differ: a split in the wrong place would show
    for n in (2, 3):
        np.testing.assert_array_equal(_stepped(model, 5, n, monkeypatch), one)


@pytest.mark.parametrize("entries", [5, 2])
def test_a_material_per_world_is_cut_with_the_worlds(entries, monkeypatch):
    # identification's hypotheses: one E per world (cut with the worlds); 2 entries for 5 worlds (world w takes
    # entry w % 2): one piece
    model = make_scene("patch").build("cpu").with_material(youngs_modulus=np.linspace(3e3, 9e3, entries))
    one = _stepped(model, 5, 1, monkeypatch)
    np.testing.assert_array_equal(_stepped(model, 5, 3, monkeypatch), one)
    # and the material matters here: the same pulls with one E move the nodes elsewhere
    uniform = _stepped(make_scene("patch").build("cpu").with_material(youngs_modulus=3e3), 5, 3, monkeypatch)
    assert np.abs(uniform - one).max() > 1e-6


def _peaks(model, W: int, threads: int, screen: bool, monkeypatch) -> tuple[np.ndarray, np.ndarray]:
    monkeypatch.setenv(ct.ENV, str(threads))
    st = make_state(model, W)
    x0 = st.positions.numpy()  # each world deformed differently
    st.positions.assign((x0 + np.random.default_rng(3).normal(0.0, 1e-3, x0.shape)).astype(np.float32))
    peaks = WorldPeaks(model, screen=screen)
    assert peaks.block_dim == 1  # the CPU's serial launch, split among the threads
    s, f = wp.zeros(W, dtype=float, device="cpu"), wp.zeros(W, dtype=float, device="cpu")
    for _ in range(2):  # the first launch runs in one piece (the module's load), the second splits
        s.fill_(123.0)
        f.fill_(123.0)
        peaks.launch(st.positions, s, f)
    return s.numpy(), f.numpy()


@pytest.mark.parametrize("material", ["one", "per world", "two entries"])
@pytest.mark.parametrize("screen", [False, True])
def test_world_peaks_split_among_threads_are_the_one_piece_peaks(material, screen, monkeypatch):
    model = make_scene("liver").build("cpu")
    E = {"one": None, "per world": np.linspace(3e3, 9e3, 5), "two entries": np.array([3e3, 9e3])}[material]
    if E is not None:
        model = model.with_material(youngs_modulus=E)
    s1, f1 = _peaks(model, 5, 1, screen, monkeypatch)
    assert len(set(np.round(s1, 7))) == 5 and len(set(np.round(f1, 6))) == 5  # every world written, each its own
    for n in (2, 3):
        s, f = _peaks(model, 5, n, screen, monkeypatch)
        np.testing.assert_array_equal(s, s1)
        np.testing.assert_array_equal(f, f1)
    if material == "per world":  # the force reads world w's own E: the same worlds with one E give other forces
        _, f_one = _peaks(model.with_material(youngs_modulus=3e3), 5, 3, screen, monkeypatch)
        assert np.abs(f_one - f1).max() > 1e-3 * np.abs(f1).max()


def test_an_error_in_a_chunk_is_raised_to_the_caller(monkeypatch):
    monkeypatch.setenv(ct.ENV, "3")
    seen = []

    def launch(w0: int, w1: int) -> None:
        seen.append((w0, w1))
        if w0 > 0:
            raise RuntimeError(f"chunk {w0}..{w1} failed")

    ct.over_worlds(6, launch, key="test-error-first")  # the first call runs in one piece
    with pytest.raises(RuntimeError, match="failed"):
        ct.over_worlds(6, launch, key="test-error-first")
    assert sorted(seen[1:]) == [(0, 2), (2, 4), (4, 6)]


def test_a_bad_thread_count_names_the_variable(monkeypatch):
    for bad in ("0", "two"):
        monkeypatch.setenv(ct.ENV, bad)
        with pytest.raises(ValueError, match=ct.ENV):
            ct.cpu_threads()
    monkeypatch.delenv(ct.ENV)
    assert 1 <= ct.cpu_threads() <= ct.MAX_THREADS


@pytest.mark.skipif(not hasattr(__import__("os"), "fork"), reason="needs fork")
def test_a_forked_child_launches_with_a_pool_of_its_own(monkeypatch):
    import os

    monkeypatch.setenv(ct.ENV, "2")
    ct.over_worlds(4, lambda w0, w1: None, key="test-fork")  # the parent's pool exists
    ct.over_worlds(4, lambda w0, w1: None, key="test-fork")
    pid = os.fork()
    if pid == 0:  # the child: a split launch must finish (the parent's worker threads are not there)
        done = []
        ct.over_worlds(4, lambda w0, w1: done.append((w0, w1)), key="test-fork")
        os._exit(0 if sorted(done) == [(0, 2), (2, 4)] else 1)
    import signal
    import time

    t_end = time.monotonic() + 60.0  # a child waiting on threads it does not have would wait forever
    while (done := os.waitpid(pid, os.WNOHANG))[0] == 0 and time.monotonic() < t_end:
        time.sleep(0.05)
    if done[0] == 0:
        os.kill(pid, signal.SIGKILL)
        os.waitpid(pid, 0)
        pytest.fail("the forked child's split launch did not finish in 60 s")
    assert os.waitstatus_to_exitcode(done[1]) == 0


def test_in_parallel_keeps_the_order_runs_on_threads_and_raises_a_failed_item(monkeypatch):
    import threading

    seen = []

    def work(i: int) -> int:
        seen.append((i, threading.current_thread().name))
        if i == 3:
            raise RuntimeError("item 3 failed")
        return 10 * i

    assert ct.in_parallel([0, 1, 2], work, key="test-tasks") == [0, 10, 20]  # first call: one after another
    assert {name for _, name in seen} == {threading.current_thread().name}
    seen.clear()
    assert ct.in_parallel([0, 1, 2], work, key="test-tasks") == [0, 10, 20]
    names = dict(seen)
    assert names[0] == threading.current_thread().name and all(n.startswith("tissue-mppi-tasks") for n in
                                                              (names[1], names[2]))  # fmt: skip
    with pytest.raises(RuntimeError, match="item 3 failed"):
        ct.in_parallel([0, 3], work, key="test-tasks")
