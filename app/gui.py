"""The control panel: scene, click mode, autonomy buttons, controller settings, status, live plots.

Callbacks only forward to the ``Session`` (which takes its lock for microseconds); ``Panel.update``
is called by the render loop to refresh the status line and the uPlot charts. The panel is the
server's shared GUI, so every tab sees and drives the same session. The settings widgets, their labels,
units, bounds and help are made from the settings' descriptions (``control.settings``): ``PANEL_SETTINGS``
names which ones the panel shows.
"""

from __future__ import annotations

import contextlib
import time
from pathlib import Path

import numpy as np
import viser
import viser.uplot as uplot

from app.assist import SUGGEST_FAILED
from app.session import Session, Snapshot
from control.loop import LoopSettings
from control.task import target_label

# (group, field) of LoopSettings shown in the Controller folder, in this order
PANEL_SETTINGS = (
    ("mppi", "rollouts"), ("mppi", "horizon"), ("mppi", "adaptive_temperature"), ("mppi", "temperature"),
    ("mppi", "noise_std"), ("mppi", "stiffness_scale"), ("plant", "youngs_modulus"), ("task", "tolerance"),
    ("run", "max_iterations"), ("mppi", "rate_limit"), ("identify", "enabled"),
)  # fmt: skip
CLICK_MODES = ("pick target", "pick grasp point", "mark fixed region", "camera only")  # the third: app/scene_edit.py
COLOURS = ("#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2", "#17becf")


def strain_scale_html(limit: float, jaw_mm: float | None = None) -> str:
    """The heatmap's colour scale: the turbo colours from strain 0 to ``limit`` (saturated above), as HTML; and what
    greyed means (the tissue a jaw holds, within ``jaw_mm`` of its grasp point, whose mean strain has a limit of its
    own, and a clamp's first ring of elements)."""
    from app.scene_view import UNMONITORED, strain_colours

    stops = strain_colours(np.linspace(0.0, limit, 9), limit)
    gradient = ", ".join(f"rgb({r},{g},{b})" for r, g, b, _ in stops)
    return (
        '<div style="font-size: 0.8em; padding: 0 0.5em">'
        f'<div style="height: 0.9em; border-radius: 3px; background: linear-gradient(to right, {gradient})"></div>'
        '<div style="display: flex; justify-content: space-between"><span>strain 0</span>'
        f"<span>{limit / 2:g}</span><span>&ge; {limit:g} (limit)</span></div>"
        + (
            f'<div><span style="color: rgb{tuple(int(c) for c in UNMONITORED)}">&#9632;</span> greyed: the tissue '
            f"a jaw holds (within {jaw_mm:g} mm of its grasp point: its mean strain, the jaw strain, has a limit of "
            "its own) and the elements touching a clamp</div>"
            if jaw_mm
            else ""
        )
        + "</div>"
    )


def notify(server: viser.ViserServer, title: str, body: str, level: str = "info", client=None, *,
           seconds: float = 6.0) -> None:  # fmt: skip
    """A notification in one tab (``client``) or in every tab, closing by itself after ``seconds``."""
    colour = {"info": "blue", "success": "green", "warning": "yellow", "error": "red"}.get(level, "blue")
    clients = [client] if client is not None else list(server.get_clients().values())
    for c in clients:
        try:
            c.add_notification(title, body, color=colour, auto_close_seconds=seconds)
        except Exception:
            pass


class Panel:
    """The GUI of the app (server-wide)."""

    def __init__(self, server: viser.ViserServer, session: Session, scene_options: tuple[str, ...],
                 on_scene_change=None, on_heatmap=None, on_record=None) -> None:  # fmt: skip
        self.server = server
        self.session = session
        self._scoring: list = []  # the "scoring candidate grasps..." notifications shown (viser NotificationHandle)
        gui = server.gui
        # no share button: viser's share link publishes the app through a public relay (on 127.0.0.1: with no token)
        gui.configure_theme(control_width="large", show_share_button=False)
        gui.add_markdown(f"**Device:** `{session.device}`")
        current = [o for o in scene_options if Path(o).stem == session.scene.name]
        self.scene = gui.add_dropdown("Scene", options=scene_options,
                                      initial_value=current[0] if current else scene_options[0])  # fmt: skip
        self.click_mode = gui.add_dropdown("Click mode", options=CLICK_MODES, initial_value=CLICK_MODES[0])
        self.start = gui.add_button("Start autonomy", color="green")
        self.pause = gui.add_button("Pause")
        self.reset = gui.add_button("Reset scene")
        self.fast = gui.add_checkbox(
            "As fast as possible", initial_value=not session.realtime,
            hint="off: the plant advances in real time (one control step of plant time per control step of wall "
                 "time, where the controller keeps up); on: flat out",
        )  # fmt: skip
        self.status = gui.add_markdown("starting...")
        with gui.add_folder("Targets"):
            self.target_index = gui.add_number("Target #", initial_value=1, min=1, step=1)
            self.goal_mm = gui.add_vector3("Goal, absolute (mm)", initial_value=(0.0, 0.0, 0.0), step=0.5,
                                           hint="where target # should go: its absolute position in the scene "
                                                "frame (mm), not an offset")  # fmt: skip
            self.remove = gui.add_button("Remove target")
            self.clear = gui.add_button("Clear targets")
        with gui.add_folder("Controller", expand_by_default=False):
            self.settings = {key: self._setting_widget(*key) for key in PANEL_SETTINGS}
        with gui.add_folder("Grasp"):
            self.suggest = gui.add_button(
                "Suggest grasp",
                hint="score candidate grasp points for the current "
                "targets and goals (a short plan each, in batched copies of the tissue); "
                "they appear on the tissue coloured by score: click one to take it",
            )
            self.use_best = gui.add_button("Use best grasp", disabled=True)
            self.grasp_info = gui.add_markdown("")
        with gui.add_folder("Stiffness", expand_by_default=False):
            self.stiffness_info = gui.add_markdown("identification off (Controller: Identify stiffness)")
        self.stiffness_plot = None
        with gui.add_folder("View"):
            self.heatmap = gui.add_checkbox("Strain heatmap", initial_value=False,
                                            hint="colour the tissue by its maximum principal strain")  # fmt: skip
            self.strain_scale = gui.add_html(strain_scale_html(session.settings.get("task", "strain_limit"),
                                             session.scene.jaw_radius * 1e3), visible=False)  # fmt: skip
            self.record = gui.add_checkbox("Record", initial_value=False)
        self._plot_key: tuple = ()
        self._status_shown = ""
        self._plotted_version = -1
        self._goal_edit = 0.0  # monotonic time of a tab's last edit of the goal box
        self._box_written = self.goal_mm.update_timestamp  # the goal box's, after the panel last wrote it
        self.err_plot = None
        self.cmd_plot = None
        self._bind(on_scene_change, on_heatmap, on_record)

    # ------------------------------------------------------------------ settings widgets
    def _setting_widget(self, group: str, name: str):
        """A widget for one setting, from its description: label with the unit people see, bounds, step, help."""
        spec = LoopSettings.describe(group, name)
        value = self.session.settings.get(group, name)
        if group == "plant" and name == "youngs_modulus" and value is None:
            value = self.session.scene.material.youngs_modulus
        gui = self.server.gui
        if spec.kind is bool:
            return gui.add_checkbox(spec.label, initial_value=bool(value), hint=spec.help)
        label = f"{spec.label} ({spec.shown_unit})" if spec.shown_unit else spec.label
        kw = {k: spec.to_display(b) for k, b in (("min", spec.lo), ("max", spec.hi)) if b is not None}
        shown = spec.to_display(value)
        return gui.add_number(label, initial_value=int(shown) if spec.kind is int else round(float(shown), 6),
                              step=spec.step or (1 if spec.kind is int else None), hint=spec.help, **kw)  # fmt: skip

    def _bind_setting(self, handle, group: str, name: str) -> None:
        spec = LoopSettings.describe(group, name)
        session, server = self.session, self.server

        @handle.on_update
        def _(event) -> None:
            value = spec.to_si(handle.value) if spec.kind is not bool else bool(handle.value)
            if spec.kind is int:
                value = int(round(value))
            try:
                session.update_setting(group, name, value)
            except ValueError as e:
                notify(server, "Setting refused", str(e), "warning", event.client)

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

        @self.fast.on_update
        def _(_) -> None:
            session.set_realtime(not self.fast.value)

        @self.suggest.on_click
        def _(event) -> None:
            ok, msg = session.suggest_grasps()
            if not ok:
                notify(server, SUGGEST_FAILED, msg, "warning", event.client)
                return
            with contextlib.suppress(Exception):  # a spinner until the outcome arrives (end_scoring)
                self._scoring.append(event.client.add_notification("Suggest grasp", msg, loading=True,
                                                                   auto_close_seconds=300.0))  # fmt: skip

        @self.use_best.on_click
        def _(event) -> None:
            ok, msg = session.accept_grasp(0)
            notify(server, "Grasp" if ok else "No grasp", msg, "success" if ok else "warning", event.client)

        @self.remove.on_click
        def _(_) -> None:
            session.remove_target(int(self.target_index.value) - 1)

        @self.clear.on_click
        def _(_) -> None:
            session.clear_targets()

        @self.goal_mm.on_update
        def _(event) -> None:
            if event.client is None:  # the panel showing the session's goal (viser calls back on the server's writes)
                return
            self._goal_edit = time.monotonic()
            q, _ = session.set_goal(int(self.target_index.value) - 1, np.asarray(self.goal_mm.value) * 1e-3)

        @self.target_index.on_update
        def _(_) -> None:
            self._goal_edit = 0.0
            self._box_written = self.goal_mm.update_timestamp  # show the new target's goal at once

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

        for (group, name), handle in self.settings.items():
            self._bind_setting(handle, group, name)
        adaptive, temperature = (
            self.settings.get(("mppi", "adaptive_temperature")),
            self.settings.get(("mppi", "temperature")),
        )
        if adaptive is not None and temperature is not None:  # a fixed temperature only means something when set
            temperature.disabled = bool(adaptive.value)

            @adaptive.on_update
            def _(_) -> None:
                temperature.disabled = bool(adaptive.value)

        if on_heatmap is not None:

            @self.heatmap.on_update
            def _(_) -> None:
                self.strain_scale.visible = bool(self.heatmap.value)
                on_heatmap(bool(self.heatmap.value))

        if on_record is not None:

            @self.record.on_update
            def _(event) -> None:
                on_record(bool(self.record.value), event.client)

    # ------------------------------------------------------------------ per frame
    def status_text(self, snap: Snapshot) -> str:
        """Mode and progress (the rate only while the plant is stepped), errors, safety, message."""

        def over(value: float, limit: float) -> str:
            return f" (**over the {limit:g} limit**)" if value > limit else ""

        lim = snap.settings
        ok = {None: "-", True: "yes", False: "no"}[snap.success]
        errs = ", ".join(f"{e:.1f}" if e >= 10 else f"{e:.2f}" for e in snap.errors_mm) or "-"
        pace = f"{snap.control_hz:.1f} Hz · {snap.realtime_factor:.2g}× real time" + (
            "" if snap.realtime else " (as fast as possible)"
        )
        if snap.mode == "autonomy":
            head = f"**autonomy** · iteration {snap.iteration} · {snap.ms_per_iteration:.0f} ms/iteration · {pace}"
        elif snap.mode == "teleop":
            head = f"**teleop** · {pace}"
        else:
            head = "**idle** · " + ("settling" if snap.stepping else "at rest (not stepping)")
            if snap.success is not None:
                head += f" · last run: {snap.iteration} iterations, {snap.ms_per_iteration:.0f} ms/iteration"
        strain_limit, force_limit = lim.get("task", "strain_limit"), lim.get("task", "force_limit")
        return (
            f"{head} · success: {ok}  \n"
            f"error (mm): {errs}  \npeak strain {snap.peak_strain:.3f}{over(snap.peak_strain, strain_limit)} · "
            f"max force {snap.max_force_n:.2f} N{over(snap.max_force_n, force_limit)}  \n"
            f"{snap.message}"
        )

    def _sync_goal_box(self) -> None:
        """The goal box shows the selected target's goal as the session has it now (a goal dragged by its gizmo, or
        clamped), not the snapshot's, which lags by seconds while the loop thread is busy: a stale goal written
        here went back to the session as an edit (viser 1.1.1 calls the box's callback on the server's own
        writes), undoing the user's. Nothing is written within 2 s of a tab's edit, nor while one is on its way:
        viser sets the box's value (and its ``update_timestamp``) before the callback that applies it runs."""
        k = int(self.target_index.value) - 1
        box = self.goal_mm
        pending = box.update_timestamp != self._box_written and time.time() - box.update_timestamp < 2.0
        if pending or time.monotonic() - self._goal_edit <= 2.0:
            return
        targets = self.session.targets
        if not 0 <= k < len(targets):
            return
        shown = tuple(round(float(x) * 1e3, 2) for x in targets[k].goal)
        if shown != tuple(box.value):
            box.value = shown
            self._box_written = box.update_timestamp

    def end_scoring(self) -> None:
        """Close the "scoring candidate grasps..." spinners (a suggestion's outcome is being shown)."""
        while self._scoring:
            with contextlib.suppress(Exception):  # the tab may have gone
                self._scoring.pop().remove()

    def update(self, snap: Snapshot | None) -> None:
        """Status and goal box (sent only when they change), plots (only for a new snapshot)."""
        if snap is None:
            return
        text = self.status_text(snap)
        if text != self._status_shown:
            self.status.content = self._status_shown = text
        self._sync_goal_box()
        self._update_grasps(snap)
        if snap.version == self._plotted_version:
            return
        self._plotted_version = snap.version
        self._update_stiffness(snap)
        K = snap.history_err_mm.shape[1]
        G = snap.history_cmd_mm.shape[1]
        key = (K, G)
        t = snap.history_t
        if len(t) < 2:  # nothing yet: an empty plot over the first second
            t = np.array([0.0, 1.0])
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
            x = uplot.Series(label="t since autonomy start / reset (s)")
            err_series = [uplot.Series(label=f"{target_label(k)} (mm)", stroke=COLOURS[k % 8], width=2)
                          for k in range(K)]  # fmt: skip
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

    # ------------------------------------------------------------------ grasps and stiffness
    def _update_grasps(self, snap: Snapshot) -> None:
        view = snap.grasps
        self.use_best.disabled = view is None
        if view is None:
            text = ""
        else:
            best = (
                f"#1: {'reaches the goal' if view.reached[0] else 'does not reach the goal'}, peak strain "
                f"{view.peak_strain[0]:.3f}"
            )
            cur = int(np.flatnonzero(view.current)[0]) if view.current.any() else -1
            now = f"the current grasp ranks #{cur + 1} (strain {view.peak_strain[cur]:.3f})" if cur >= 0 else ""
            text = (f"{len(view.points)} grasps scored in {view.seconds:.1f} s (predicted by a short plan); {best}; "
                    f"{now}. Green to yellow reach the goal (best first), grey do not; click a sphere to "
                    "take it.")  # fmt: skip
        if text != self.grasp_info.content:
            self.grasp_info.content = text

    def _update_stiffness(self, snap: Snapshot) -> None:
        """The estimate with its 1 sigma and the plant's true E (labelled: only a simulation knows it), live."""
        st = snap.stiffness
        if st is None:
            text = (
                "identification off (Controller: Identify stiffness)"
                if not snap.settings.identify.enabled
                else "identifying: waiting for the first controlled step"
            )
            if text != self.stiffness_info.content:
                self.stiffness_info.content = text
            return
        others = "".join(f" · {k} factor {v:.2f} ± {sd:.2f}" for k, (v, sd) in st.other.items())
        self.stiffness_info.content = (
            f"**E estimate {st.estimate / 1e3:.2f} ± {st.std / 1e3:.2f} kPa**{others}  \n"
            f"plant's true E {st.true / 1e3:.2f} kPa (shown because this is a simulation: a real robot would not "
            "know it)"
        )
        t = st.history_t if len(st.history_t) >= 2 else np.array([0.0, 1.0])
        pad = (lambda a: a) if len(st.history_t) >= 2 else (lambda a: np.full(2, a[-1] if len(a) else np.nan))
        est, sd, true = pad(st.history_estimate) / 1e3, pad(st.history_std) / 1e3, pad(st.history_true) / 1e3
        data = (t, est, est - sd, est + sd, true)
        if self.stiffness_plot is None:
            series = (uplot.Series(label="t (s)"), uplot.Series(label="E estimate (kPa)", stroke="#1f77b4", width=2),
                      uplot.Series(label="- 1 sigma", stroke="#9ecae1", width=1),
                      uplot.Series(label="+ 1 sigma", stroke="#9ecae1", width=1),
                      uplot.Series(label="plant's true E (simulation only) (kPa)", stroke="#d62728", width=1.5,
                                   dash=(6.0, 4.0)))  # fmt: skip
            self.stiffness_plot = self.server.gui.add_uplot(
                data, series, title="Identified stiffness against the plant's (kPa)",
                scales={"x": uplot.Scale(time=False, auto=True)}, aspect=1.6,
            )  # fmt: skip
        else:
            self.stiffness_plot.data = data
