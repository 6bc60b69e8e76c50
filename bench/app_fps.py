"""Mesh frames per second that reach a client of the web app while autonomy runs (target: at least 15).

Runs the real server in this process (``app.serve.make_app``: session thread running MPPI, render
loop at 20 fps) and connects a plain websocket client (viser protocol, no rendering) that counts
the websocket frames carrying a ``/tissue`` vertex update. Warm-up (kernel load, first iterations)
is excluded. Prints one row per scene.

    python -m bench.app_fps --scenes patch liver --seconds 20
"""

from __future__ import annotations

import argparse
import asyncio
import threading
import time

import numpy as np

from sim.warp_setup import configure_warp


def carries_mesh(frame: bytes) -> bool:
    """Does one viser websocket frame update the tissue mesh? (header: 8 B raw size, 8 B zstd size, msgpack)"""
    import msgspec
    import zstandard

    raw_size, n = int.from_bytes(frame[:8], "little"), int.from_bytes(frame[8:16], "little")
    packed = zstandard.ZstdDecompressor().decompress(frame[16 : 16 + n], max_output_size=raw_size)
    inner = msgspec.msgpack.decode(packed)
    for m in inner["messages"]:
        name = m.get("name")
        if name == "/tissue_heat" or (name == "/tissue" and "vertices" in str(m.get("updates", m.get("props", "")))):
            return True
    return False


def count_mesh_frames(port: int, seconds: float, out: dict) -> None:
    import viser
    import websockets

    async def run() -> None:
        async with websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=[f"viser-v{viser.__version__}"],
                                      max_size=None) as ws:  # fmt: skip
            t_end = time.perf_counter() + seconds
            n = total = 0
            while (left := t_end - time.perf_counter()) > 0:
                try:
                    msg = await asyncio.wait_for(ws.recv(), timeout=left)
                except asyncio.TimeoutError:
                    break
                total += 1
                if isinstance(msg, bytes) and carries_mesh(msg):
                    n += 1
            out["mesh_frames"], out["frames"] = n, total

    asyncio.run(run())


class MeshCounter(threading.Thread):
    """A websocket client of the app (viser protocol, no rendering) on its own thread until ``stop`` is set: counts
    every frame and, with ``count_mesh``, the frames carrying a tissue vertex update (decoding each frame costs the
    client CPU: off where a benchmark measures the machine's CPU)."""

    def __init__(self, port: int, count_mesh: bool = True, gate=None, gates: dict | None = None) -> None:
        super().__init__(daemon=True)
        self.port = port
        self.count_mesh = count_mesh
        self.gate = gate  # () -> bool: mesh frames received while it holds are counted again in gated_mesh_frames
        self.gates = gates or {}  # name -> () -> bool: the same per name, in gated[name]
        self.frames = 0
        self.mesh_frames = 0
        self.gated_mesh_frames = 0
        self.gated = dict.fromkeys(self.gates, 0)
        self.stop = threading.Event()
        self.connected = threading.Event()
        self.error: str | None = None

    def run(self) -> None:
        import viser
        import websockets

        async def main() -> None:
            async with websockets.connect(f"ws://127.0.0.1:{self.port}", subprotocols=[f"viser-v{viser.__version__}"],
                                          max_size=None) as ws:  # fmt: skip
                self.connected.set()
                while not self.stop.is_set():
                    try:
                        msg = await asyncio.wait_for(ws.recv(), timeout=0.5)
                    except asyncio.TimeoutError:
                        continue
                    self.frames += 1
                    if self.count_mesh and isinstance(msg, bytes) and carries_mesh(msg):
                        self.mesh_frames += 1
                        if self.gate is not None and self.gate():
                            self.gated_mesh_frames += 1
                        for name, holds in self.gates.items():
                            self.gated[name] += bool(holds())

        try:
            asyncio.run(main())
        except Exception as e:  # reported in the table, not a crash of the measurement
            if not self.stop.is_set():  # (the server closing at the end is no error)
                self.error = f"{type(e).__name__}: {e}"
            self.connected.set()


def main() -> None:
    configure_warp()
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", nargs="+", default=["patch", "liver"])
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--warmup", type=float, default=8.0)
    ap.add_argument("--heatmap", action="store_true", help="strain heatmap on (the mesh goes as GLB each frame)")
    args = ap.parse_args()

    from app.serve import make_app

    rows = []
    for name in args.scenes:
        app = make_app(name, device="cpu", port=8170)
        s = app.session
        s.step_once()
        V = s.scene.surface_vertices
        top = np.where(V[:, 2] >= np.percentile(V[:, 2], 80))[0]
        free = [v for v in top[np.argsort(np.linalg.norm(V[top, :2] - V[:, :2].mean(axis=0), axis=1))]
                if not s._vertex_clamped[v]]  # fmt: skip
        s.add_target_vertex(int(free[0]))
        s.set_goal(0, V[free[0]] + [0.012, 0.0, 0.0])
        s.update_setting("run", "max_iterations", 100000)
        app.view.heatmap = args.heatmap
        s.start()
        s.start_autonomy()
        render = threading.Thread(target=app.run, args=(args.warmup + args.seconds + 1.0,))
        render.start()
        time.sleep(args.warmup)
        it0 = s.snapshot.iteration
        result: dict = {}
        client = threading.Thread(target=count_mesh_frames, args=(app.server.get_port(), args.seconds, result))
        t0 = time.perf_counter()
        client.start()
        client.join()
        el = time.perf_counter() - t0
        iters = s.snapshot.iteration - it0
        render.join()
        s.close()
        app.server.stop()
        rows.append((name, result.get("mesh_frames", 0) / el, result.get("frames", 0) / el, iters / el,
                     s.snapshot.ms_per_iteration))  # fmt: skip
    print(f"\nheatmap {'on' if args.heatmap else 'off'}")
    print(f"{'scene':<14} {'mesh frames/s':>14} {'ws frames/s':>12} {'MPPI it/s':>10} {'ms/iteration':>13}")
    for r in rows:
        print(f"{r[0]:<14} {r[1]:14.1f} {r[2]:12.1f} {r[3]:10.2f} {r[4]:13.0f}")


if __name__ == "__main__":
    main()
