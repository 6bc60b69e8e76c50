"""Editing the scene in the web app: mark fixed regions on a user's organ by clicking it, and save the scene as a
scenario file that reproduces it (``tissue-mppi run FILE``, ``serve --scenario FILE``).

- Click mode "mark fixed region": a click on the tissue adds a fixed region, a sphere of "Fixed region radius (mm)"
  about the clicked point (at rest), to the scene's ``[mesh]`` description (``[[mesh.fixed]] sphere_mm``); the scene
  is rebuilt with it, the targets and goals kept. Only a scene from a mesh file has a description to add to
  (``serve --mesh FILE`` or a scenario with ``[mesh]``).
- "Pick grasp point" (the panel's own click mode) moves the grasp; "Save scenario" writes the scene's description
  (or the shipped scene's name), the grippers, the targets and goals and the settings that differ from the
  defaults to the file named in "Scenario file" (``control.scenario_file``).

Callbacks only build the edited scene and hand it to the session (``Session.edit_scene``); nothing here steps the
plant.
"""

from __future__ import annotations

import threading
from pathlib import Path

import numpy as np
import viser

from app.gui import notify
from app.session import Session

MARK_FIXED = "mark fixed region"
DEFAULT_RADIUS_MM = 15.0


class SceneEditor:
    """The "Scene" folder of the panel: the fixed-region brush, undo, the scenario file and its Save button."""

    def __init__(self, server: viser.ViserServer, session: Session, save_dir: Path | None = None) -> None:
        self.server = server
        self.session = session
        self.save_dir = Path.cwd() if save_dir is None else Path(save_dir)
        self._lock = threading.Lock()  # one edit at a time (callbacks run on viser's threads)
        gui = server.gui
        with gui.add_folder("Scene"):
            self.radius = gui.add_number("Fixed region radius (mm)", initial_value=DEFAULT_RADIUS_MM, min=1.0,
                                         max=200.0, step=1.0,
                                         hint=f"click mode '{MARK_FIXED}': a click clamps the tissue within this "
                                              "distance of the clicked point")  # fmt: skip
            self.undo = gui.add_button("Undo fixed region", hint="remove the last fixed region marked")
            self.path = gui.add_text("Scenario file", initial_value="my_organ.toml",
                                     hint="where Save scenario writes (relative to where serve runs)")  # fmt: skip
            self.save = gui.add_button("Save scenario", hint="write the scene, grasp, targets and goals as a scenario "
                                       "TOML: tissue-mppi run FILE runs it")  # fmt: skip
        self.undo.on_click(lambda e: self._report(self.undo_fixed(), e.client))
        self.save.on_click(lambda e: self._report(self.save_scenario(self.path.value), e.client, "Saved"))

    def _report(self, result: tuple[bool, str], client, title: str = "Scene") -> None:
        ok, text = result
        notify(self.server, title if ok else "Not done", text, "success" if ok else "warning", client)

    # ------------------------------------------------------------------ edits
    def mark_fixed(self, vertex: int) -> tuple[bool, str]:
        """Clamp the tissue within the brush radius of display ``vertex`` (at rest): one more ``[[mesh.fixed]]``."""
        from sim.regions import parse_region

        scene = self.session.scene
        spec = scene.source
        if spec is None:
            return False, ("a fixed region can be marked on a scene from a mesh file only (serve --mesh FILE, or a "
                           f"scenario with a [mesh] section); {scene.name!r} is a shipped scene")  # fmt: skip
        centre = np.asarray(scene.surface_vertices[int(vertex)], float) * 1e3
        r = float(self.radius.value)
        region = parse_region({"sphere_mm": [*np.round(centre, 2).tolist(), r]}, f"mesh.fixed[{len(spec.fixed)}]")
        return self._rebuild(spec.with_fixed([*spec.fixed, region]),
                             f"fixed: the tissue within {r:g} mm of {np.round(centre, 1).tolist()} mm")  # fmt: skip

    def undo_fixed(self) -> tuple[bool, str]:
        """Remove the last fixed region."""
        spec = self.session.scene.source
        if spec is None or not spec.fixed:
            return False, "no fixed region to remove"
        return self._rebuild(spec.with_fixed(list(spec.fixed[:-1])), f"removed {spec.fixed[-1].describe()}")

    def _rebuild(self, spec, text: str) -> tuple[bool, str]:
        from sim.mesh_scene import build_mesh_scene

        with self._lock:
            old = self.session.scene
            try:
                scene = build_mesh_scene(spec).with_grippers(old.gripper_points)
                scene.build()  # refuse here what the plant could not take (a grasp inside the new region)
            except ValueError as e:
                return False, str(e)
            self.session.edit_scene(scene)
        regions = f"{len(spec.fixed)} fixed region{'s' if len(spec.fixed) != 1 else ''}"
        return True, f"{text} ({regions}, {len(scene.fixed)} fixed nodes)"

    def save_scenario(self, name: str) -> tuple[bool, str]:
        """Write the scene as it is now to ``name`` (a .toml; relative to ``save_dir``)."""
        from control.scenario_file import save_scenario, scenario_document
        from sim.files import OutputError, output_path

        try:
            path = output_path(self.save_dir / Path(str(name).strip()), ".toml", "Scenario file")
        except OutputError as e:
            return False, str(e)
        session = self.session
        targets = session.targets
        if not targets:
            return False, "pick a target and set its goal first (a scenario needs at least one)"
        scene = session.scene
        doc = scenario_document(scene, session.settings, [(t.vertex, t.rest, t.goal) for t in targets],
                                folder=path.parent, description=f"{scene.name}: saved from the web app")  # fmt: skip
        try:
            save_scenario(path, doc)
        except (OSError, ValueError) as e:
            return False, f"cannot write {path}: {e}"
        return True, f"wrote {path} (tissue-mppi run {path})"
