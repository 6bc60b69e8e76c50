"""The control panel: scene, click mode, autonomy buttons, controller settings, status, live plots.

Callbacks only forward to the ``Session`` (which takes its lock for microseconds); ``Panel.update``
is called by the render loop to refresh the status line and the uPlot charts. The panel is the
server's shared GUI, so every tab sees and drives the same session.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import viser
import viser.uplot as uplot

from app.session import Session, Snapshot

CLICK_MODES = ("pick target", "pick grasp point", "camera only")
COLOURS = ("#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2", "#17becf")


def notify(server: viser.ViserServer, title: str, body: str, level: str = "info", client=None) -> None:
    """A notification in one tab (``client``) or in every tab."""
    colour = {"info": "blue", "success": "green", "warning": "yellow", "error": "red"}.get(level, "blue")
    clients = [client] if client is not None else list(server.get_clients().values())
    for c in clients:
        try:
            c.add_notification(title, body, color=colour, auto_close_seconds=6.0)
        except Exception:
            pass


class Panel:
    """The GUI of the app (server-wide)."""

    def __init__(self, server: viser.ViserServer, session: Session, scene_options: tuple[str, ...],
                 on_scene_change=None, on_heatmap=None, on_record=None) -> None:  # fmt: skip
        self.server = server
        self.session = session
        gui = server.gui
        gui.configure_theme(control_width="large")
        gui.add_markdown(f"**Device:** `{session.device}`")
        current = [o for o in scene_options if Path(o).stem == session.scene.name]
        self.scene = gui.add_dropdown("Scene", options=scene_options,
                                      initial_value=current[0] if current else scene_options[0])  # fmt: skip
        self.click_mode = gui.add_dropdown("Click mode", options=CLICK_MODES, initial_value=CLICK_MODES[0])
        self.start = gui.add_button("Start autonomy", color="green")
        self.pause = gui.add_button("Pause")
        self.reset = gui.add_button("Reset scene")
        self.status = gui.add_markdown("starting...")
        with gui.add_folder("Targets"):
            self.target_index = gui.add_number("Target #", initial_value=1, min=1, step=1)
            self.goal_mm = gui.add_vector3("Goal (mm)", initial_value=(0.0, 0.0, 0.0), step=0.5,
                                           hint="goal of target #, scene frame")  # fmt: skip
            self.remove = gui.add_button("Remove target")
            self.clear = gui.add_button("Clear targets")
        s = session.settings
        with gui.add_folder("Controller", expand_by_default=False):
            self.rollouts = gui.add_number("Rollouts M", initial_value=s.rollouts, min=1, max=4096, step=1)
            self.horizon = gui.add_number("Horizon", initial_value=s.horizon, min=1, max=100, step=1)
            self.temperature = gui.add_number("Temperature", initial_value=s.temperature, min=0.0, step=0.1,
                                              hint="MPPI lambda; 0 = adaptive")  # fmt: skip
            self.noise = gui.add_number("Noise (mm)", initial_value=s.noise_mm, min=0.0, max=50.0, step=0.05)
            self.mismatch = gui.add_number("Predictor mismatch", initial_value=s.mismatch, min=0.05, max=20.0,
                                           step=0.05, hint="predictor stiffness / plant stiffness")  # fmt: skip
            e_kpa = (s.youngs_modulus or session.scene.material.youngs_modulus) / 1e3
            self.stiffness = gui.add_number("Tissue stiffness (kPa)", initial_value=round(e_kpa, 3), min=0.01,
                                            max=1e5, step=0.1)  # fmt: skip
            self.tolerance = gui.add_number("Tolerance (mm)", initial_value=s.tolerance_mm, min=0.01, step=0.1)
            self.max_iter = gui.add_number("Max iterations", initial_value=s.max_iterations, min=1, step=1)
            self.rate = gui.add_number("Rate limit (mm/step)", initial_value=s.rate_limit_mm, min=0.01, max=50.0,
                                       step=0.1)  # fmt: skip
        with gui.add_folder("View"):
            self.heatmap = gui.add_checkbox("Strain heatmap", initial_value=False)
            self.record = gui.add_checkbox("Record", initial_value=False)
        self._plot_key: tuple = ()
        self._goal_edit = 0.0
        self.err_plot = None
        self.cmd_plot = None
        self._bind(on_scene_change, on_heatmap, on_record)

    # ------------------------------------------------------------------ callbacks
    def _bind(self, on_scene_change, on_heatmap, on_record) -> None:
        session, server = self.session, self.server

        @self.start.on_click
        def _(event) -> None:
            ok, msg = session.start_autonomy()
            if not ok:
                notify(server, "Cannot start autonomy", msg, "warning", event.client)

        @self.pause.on_click
        def _(_) -> None:
            session.pause()

        @self.reset.on_click
        def _(_) -> None:
            session.reset_scene()

        @self.remove.on_click
        def _(_) -> None:
            session.remove_target(int(self.target_index.value) - 1)

        @self.clear.on_click
        def _(_) -> None:
            session.clear_targets()

        @self.goal_mm.on_update
        def _(event) -> None:
            self._goal_edit = time.monotonic()
            q, _ = session.set_goal(int(self.target_index.value) - 1, np.asarray(self.goal_mm.value) * 1e-3)

        @self.target_index.on_update
        def _(_) -> None:
            self._goal_edit = 0.0

        @self.scene.on_update
        def _(event) -> None:
            if Path(self.scene.value).stem == session.scene.name:
                return
            try:
                session.set_scene(self.scene.value)
            except Exception as e:  # a bad mesh must not take the server down
                notify(server, "Cannot load scene", f"{self.scene.value}: {e}", "error", event.client)
                return
            if on_scene_change is not None:
                on_scene_change(self.scene.value)

        def setting(handle, key, scale=1.0):
            @handle.on_update
            def _(event) -> None:
                value = handle.value
                try:
                    session.update_settings(**{key: type(value)(value * scale) if scale != 1.0 else value})
                except ValueError as e:
                    notify(server, "Setting refused", str(e), "warning", event.client)

        setting(self.rollouts, "rollouts")
        setting(self.horizon, "horizon")
        setting(self.temperature, "temperature")
        setting(self.noise, "noise_mm")
        setting(self.mismatch, "mismatch")
        setting(self.stiffness, "youngs_modulus", 1e3)
        setting(self.tolerance, "tolerance_mm")
        setting(self.max_iter, "max_iterations")
        setting(self.rate, "rate_limit_mm")

        if on_heatmap is not None:

            @self.heatmap.on_update
            def _(_) -> None:
                on_heatmap(bool(self.heatmap.value))

        if on_record is not None:

            @self.record.on_update
            def _(event) -> None:
                on_record(bool(self.record.value), event.client)

    # ------------------------------------------------------------------ per frame
    def status_text(self, snap: Snapshot) -> str:
        def over(value: float, limit: float) -> str:
            return f" (**over the {limit:g} limit**)" if value > limit else ""

        lim = snap.settings

        ok = {None: "-", True: "yes", False: "no"}[snap.success]
        errs = ", ".join(f"{e:.1f}" for e in snap.errors_mm) or "-"
        return (
            f"**{snap.mode}** · iteration {snap.iteration} · {snap.ms_per_iteration:.0f} ms/iteration · "
            f"{snap.control_hz:.1f} Hz · success: {ok}  \n"
            f"error (mm): {errs}  \npeak strain {snap.peak_strain:.3f}{over(snap.peak_strain, lim.strain_limit)} · "
            f"max force {snap.max_force_n:.2f} N{over(snap.max_force_n, lim.force_limit_n)}  \n"
            f"{snap.message}"
        )

    def update(self, snap: Snapshot | None) -> None:
        if snap is None:
            return
        self.status.content = self.status_text(snap)
        k = int(self.target_index.value) - 1
        if 0 <= k < len(snap.goals) and time.monotonic() - self._goal_edit > 2.0:
            shown = tuple(round(float(x) * 1e3, 2) for x in snap.goals[k])
            if shown != tuple(self.goal_mm.value):
                self.goal_mm.value = shown
        K = snap.history_err_mm.shape[1]
        G = snap.history_cmd_mm.shape[1]
        key = (K, G)
        t = snap.history_t
        if len(t) < 2:
            t = np.array([0.0, 1e-3])
            err = np.full((2, K), np.nan)
            cmd = np.full((2, G, 3), np.nan)
        else:
            err, cmd = snap.history_err_mm, snap.history_cmd_mm
        err_data = (t, *[err[:, k] for k in range(K)]) if K else (t, np.full(len(t), np.nan))
        cmd_data = (t, *[cmd[:, g, a] for g in range(G) for a in range(3)])
        if key != self._plot_key:
            for p in (self.err_plot, self.cmd_plot):
                if p is not None:
                    p.remove()
            x = uplot.Series(label="t (s)")
            err_series = [uplot.Series(label=f"target {k + 1} (mm)", stroke=COLOURS[k % 8], width=2) for k in range(K)]
            if not K:
                err_series = [uplot.Series(label="no targets", stroke="#999999")]
            cmd_series = [uplot.Series(label=f"g{g + 1} {'xyz'[a]} (mm)", stroke=COLOURS[(3 * g + a) % 8], width=1.5)
                          for g in range(G) for a in range(3)]  # fmt: skip
            scales = {"x": uplot.Scale(time=False, auto=True)}
            self.err_plot = self.server.gui.add_uplot(err_data, (x, *err_series), title="Error per target (mm)",
                                                      scales=scales, aspect=1.6)  # fmt: skip
            self.cmd_plot = self.server.gui.add_uplot(cmd_data, (x, *cmd_series), title="Gripper commands (mm)",
                                                      scales=scales, aspect=1.6)  # fmt: skip
            self._plot_key = key
        else:
            self.err_plot.data = err_data
            self.cmd_plot.data = cmd_data
