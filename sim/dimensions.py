"""Scene dimensions and tissue constants, in one module that imports nothing (SI units: m, Pa, kg/m^3).

Frames (documented in docs/scenes.md):
  * patch: a 10 cm x 10 cm x 3 mm slab, mid-surface z = 0, corners at (+-0.05, +-0.05, 0).
  * liver: about 25 x 15 x 8 cm, longest axis x, bounding box centred on x = y = 0, its flat visceral
    (lower) surface resting on the support plane z = 0. Thick domed right lobe at -x, thin left lobe at
    +x, the posterior edge at +y (thicker), the free anterior (inferior) edge at -y.
"""

from __future__ import annotations

PATCH_SIZE = 0.10  # m, side of the square patch
PATCH_THICKNESS = 0.003  # m
PATCH_CELLS = (10, 10, 1)

LIVER_HALF_LENGTH = 0.13  # m, along x (before the display surface is centred)
LIVER_HALF_WIDTH = 0.075  # m, along y
LIVER_HEIGHT = 0.08  # m, thickest point above the flat lower surface

# Tet grid spacing of the liver by resolution name (m): the CPU default keeps an MPPI iteration interactive on
# 2 cores, the fine one (at least 6,000 liver tets) is the CUDA default. Any ``liver@<mm>mm`` is allowed.
LIVER_CELL = 0.016
LIVER_FINE_CELL = 0.010

# Coronary ligament / bare area: the posterior band of the liver's lower surface is tied (eq. 6) to a strip of
# diaphragm-like soft tissue whose posterior edge and ends are clamped to the body wall.
LIGAMENT_BAND = 0.03  # m: liver nodes on the lower surface within this distance of the posterior outline
LIGAMENT_X_RANGE = (-0.13, 0.03)  # m: the band spans the right lobe and the middle (the left tip is clamped)
LIGAMENT_OVERHANG = 0.02  # m: the strip reaches this far beyond the liver's posterior edge
LIGAMENT_THICKNESS = 0.006  # m
LIGAMENT_STIFFNESS_SCALE = 2.0  # strip E / liver E (diaphragm and ligament tissue, stiffer than parenchyma)

LIVER_CLAMP_RADIUS = 0.025  # m: liver nodes this close to the left lobe's tip are clamped (the paper's corner)
# m: a gripper holds the liver's surface nodes this close to its grasp point: a grasper's 20 x 5 mm jaws closed
# over the liver's edge with a 10 mm bite, as the 16 mm grid resolves it (2 nodes; 11 on the 10 mm grid). A single
# node (a 10 x 5 mm contact on either grid) does not lift the lobe: the soft tissue tents around it (docs/scenes.md)
LIVER_GRASP_RADIUS = 0.015

# translation from the liver's local frame (sim.geometry) to the scene frame: centres the display surface's
# bounding box on x = y = 0 (= -centre of geometry.liver_surface().bounds; tests/test_scenes.py checks it)
LIVER_LOCAL_TO_SCENE = (0.005146295896559565, -0.0012291144204124443, 0.0)

LIVER_YOUNGS_MODULUS = 5e3  # Pa (shear modulus about 1.8 kPa at nu = 0.45)


# m: the triangulation scene's anchor (the liver node nearest it is clamped) and its two grasps (on the display
# surface nearest these points): both grasps on the free anterior side of the right lobe, away from the ligament
TRIANGULATION_ANCHOR = (0.0, 0.02, 0.07)
TRIANGULATION_GRIPPERS = ((-0.085, -0.03, 0.05), (-0.03, -0.06, 0.04))
