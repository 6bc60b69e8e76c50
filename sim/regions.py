"""Regions of a mesh by geometry or by name: which nodes are fixed or tied, which tets are stiffer.

A region is a table with exactly one selector key (coordinates in the scene frame, after the mesh's unit, axes and
placement, in millimetres; z is up):

- ``box_mm = [x0, y0, z0, x1, y1, z1]``: nodes in the box (tets: whose centre is);
- ``sphere_mm = [cx, cy, cz, r]``: nodes within ``r`` of the centre;
- ``lowest_mm = N`` / ``highest_mm = N``: nodes within N mm of the mesh's lowest / highest point along up (z);
- ``half_space = { point_mm = [x, y, z], normal = [nx, ny, nz] }``: nodes on the side the normal points away from
  ((x - point) . normal <= 0);
- ``nodes = [i, j, ...]``: node indices of the tet mesh (as ``Save scenario`` writes them);
- ``group = "name"``: a gmsh physical group of the file (by its name, or its number where unnamed).

``parse_region`` checks a table (``RegionError`` naming the key and what is allowed); ``Region.nodes`` and
``Region.tets`` select from a mesh, and a region that selects nothing is refused with the mesh's extent.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

SELECTORS = ("box_mm", "sphere_mm", "lowest_mm", "highest_mm", "half_space", "nodes", "group")
_NUM = (int, float)


class RegionError(ValueError):
    """A region table that cannot be used; the message names it and what is allowed."""


def _numbers(value, n: int, name: str) -> np.ndarray:
    ok = isinstance(value, list) and len(value) == n and all(isinstance(v, _NUM) and not isinstance(v, bool)
                                                              for v in value)  # fmt: skip
    if not ok or not np.all(np.isfinite(np.asarray(value, float))):
        raise RegionError(f"{name} must be a list of {n} finite numbers, got {value!r}")
    return np.asarray(value, float)


@dataclass(frozen=True)
class Region:
    """One selector (``kind`` in ``SELECTORS``) with its value in SI (m) where it is a length."""

    kind: str
    value: object
    name: str  # how the scenario names it, e.g. "mesh.fixed[0]"

    def describe(self) -> str:
        """'box_mm = [...]' as the scenario file has it."""
        v = self.value
        if self.kind in ("box_mm", "sphere_mm"):
            return f"{self.kind} = {[round(float(x) * 1e3, 3) for x in v]}"
        if self.kind in ("lowest_mm", "highest_mm"):
            return f"{self.kind} = {float(v) * 1e3:g}"
        if self.kind == "half_space":
            p, n = v
            return f"half_space point_mm = {np.round(p * 1e3, 3).tolist()}, normal = {np.round(n, 4).tolist()}"
        if self.kind == "nodes":
            return f"nodes = [{len(v)} node indices]"
        return f"group = {v!r}"

    def contains(self, points: np.ndarray, all_points: np.ndarray) -> np.ndarray:
        """(P,) bool: which of ``points`` (P, 3) m lie in the region; ``all_points``: the whole mesh (for lowest /
        highest). Not for ``nodes`` / ``group``."""
        p = np.asarray(points, float).reshape(-1, 3)
        tol = 1e-9
        if self.kind == "box_mm":
            b = np.asarray(self.value)
            return np.all((p >= b[:3] - tol) & (p <= b[3:] + tol), axis=1)
        if self.kind == "sphere_mm":
            c = np.asarray(self.value)
            return np.linalg.norm(p - c[:3], axis=1) <= c[3] + tol
        if self.kind == "lowest_mm":
            return p[:, 2] <= all_points[:, 2].min() + float(self.value) + tol
        if self.kind == "highest_mm":
            return p[:, 2] >= all_points[:, 2].max() - float(self.value) - tol
        if self.kind == "half_space":
            point, normal = self.value
            return (p - point) @ normal <= tol
        raise AssertionError(self.kind)

    def nodes(self, nodes: np.ndarray, groups: dict[str, np.ndarray] | None = None,
              candidates: np.ndarray | None = None) -> np.ndarray:  # fmt: skip
        """Sorted node indices of ``nodes`` (N, 3) m in the region, among ``candidates`` (default all); refused
        (``RegionError``) where it selects none."""
        nodes = np.asarray(nodes, float)
        cand = np.arange(len(nodes)) if candidates is None else np.asarray(candidates, int)
        if self.kind == "nodes":
            idx = np.asarray(self.value, int)
            bad = idx[(idx < 0) | (idx >= len(nodes))]
            if len(bad):
                last = len(nodes) - 1
                raise RegionError(f"{self.name}: node {int(bad[0])} does not exist (the mesh has nodes 0..{last})")
            sel = np.intersect1d(idx, cand)
        elif self.kind == "group":
            groups = groups or {}
            if self.value not in groups:
                have = ", ".join(sorted(groups)) or "none"
                raise RegionError(f"{self.name}: group {self.value!r} is not in the mesh file (its groups: {have})")
            sel = np.intersect1d(groups[self.value], cand)
        else:
            sel = cand[self.contains(nodes[cand], nodes[cand])]
        if len(sel) == 0:
            where = extent_text(nodes[cand])
            raise RegionError(f"{self.name} ({self.describe()}) selects no node of the mesh; {where}")
        return np.unique(sel)

    def tets(self, nodes: np.ndarray, tets: np.ndarray, groups: dict[str, np.ndarray] | None = None) -> np.ndarray:
        """(T,) bool: tets in the region: whose centre is in it (geometric selectors), all of whose nodes are
        (``nodes`` / ``group``); refused where it selects none."""
        nodes, tets = np.asarray(nodes, float), np.asarray(tets, int)
        if self.kind in ("nodes", "group"):
            mask = np.all(np.isin(tets, self.nodes(nodes, groups)), axis=1)
        else:
            mask = self.contains(nodes[tets].mean(axis=1), nodes)
        if not mask.any():
            raise RegionError(f"{self.name} ({self.describe()}) holds no tet (by its centre); {extent_text(nodes)}")
        return mask


def extent_text(points: np.ndarray) -> str:
    """'the mesh spans x in [a, b], y in [...], z in [...] mm'."""
    lo, hi = points.min(axis=0) * 1e3, points.max(axis=0) * 1e3
    return "the mesh spans " + ", ".join(f"{a} in [{lo[k]:.1f}, {hi[k]:.1f}]" for k, a in enumerate("xyz")) + " mm"


def parse_region(table, name: str, extra: tuple[str, ...] = ()) -> Region:
    """The ``Region`` of a scenario table with exactly one selector key; other keys must be in ``extra`` (the
    caller's, e.g. a tie's ``thickness_mm``)."""
    if not isinstance(table, dict):
        raise RegionError(f"{name} must be a table with one of {', '.join(SELECTORS)}, got {table!r}")
    unknown = [k for k in table if k not in SELECTORS and k not in extra]
    if unknown:
        raise RegionError(f"unknown key {name}.{unknown[0]!r}; allowed: {', '.join((*SELECTORS, *extra))}")
    given = [k for k in table if k in SELECTORS]
    if len(given) != 1:
        which = f"{len(given)} ({', '.join(given)})" if given else "none"
        raise RegionError(f"{name} needs exactly one of {', '.join(SELECTORS)}; it has {which}")
    kind = given[0]
    v = table[kind]
    key = f"{name}.{kind}"
    if kind == "box_mm":
        b = _numbers(v, 6, key) * 1e-3
        if np.any(b[3:] < b[:3]):
            raise RegionError(f"{key} = {v!r}: give [x0, y0, z0, x1, y1, z1] with x1 >= x0, y1 >= y0, z1 >= z0")
        value = b
    elif kind == "sphere_mm":
        s = _numbers(v, 4, key) * 1e-3
        if s[3] <= 0:
            raise RegionError(f"{key} = {v!r}: the radius (the fourth number) must be > 0 mm")
        value = s
    elif kind in ("lowest_mm", "highest_mm"):
        if isinstance(v, bool) or not isinstance(v, _NUM) or not np.isfinite(v) or v < 0:
            raise RegionError(f"{key} must be a number >= 0 (mm), got {v!r}")
        value = float(v) * 1e-3
    elif kind == "half_space":
        if not isinstance(v, dict) or set(v) != {"point_mm", "normal"}:
            raise RegionError(f"{key} must be {{ point_mm = [x, y, z], normal = [nx, ny, nz] }}, got {v!r}")
        n = _numbers(v["normal"], 3, f"{key}.normal")
        if np.linalg.norm(n) == 0:
            raise RegionError(f"{key}.normal must not be zero")
        value = (_numbers(v["point_mm"], 3, f"{key}.point_mm") * 1e-3, n / np.linalg.norm(n))
    elif kind == "nodes":
        if not isinstance(v, list) or not v or not all(isinstance(i, int) and not isinstance(i, bool) for i in v):
            raise RegionError(f"{key} must be a non-empty list of node indices (integers), got {v!r}")
        value = tuple(int(i) for i in v)
    else:
        if isinstance(v, int) and not isinstance(v, bool):
            v = str(v)
        if not isinstance(v, str) or not v:
            raise RegionError(f"{key} must be a group name (a string, or its number), got {v!r}")
        value = v
    return Region(kind, value, name)


def region_to_toml(region: Region) -> dict:
    """The scenario table of ``region`` (the inverse of ``parse_region``; lengths back in mm)."""
    v = region.value
    if region.kind in ("box_mm", "sphere_mm"):
        return {region.kind: [round(float(x) * 1e3, 4) for x in v]}
    if region.kind in ("lowest_mm", "highest_mm"):
        return {region.kind: round(float(v) * 1e3, 4)}
    if region.kind == "half_space":
        return {"half_space": {"point_mm": [round(float(x) * 1e3, 4) for x in v[0]],
                               "normal": [round(float(x), 6) for x in v[1]]}}  # fmt: skip
    if region.kind == "nodes":
        return {"nodes": [int(i) for i in v]}
    return {"group": v}
