"""Millimetre input at the edges (CLI flags): parsed into SI here."""

from __future__ import annotations

import numpy as np


def parse_vector_mm(text: str, flag: str) -> np.ndarray:
    """'DX,DY,DZ' in mm -> (3,) array in mm; a clear error names the flag otherwise."""
    parts = [p for p in text.replace(" ", "").split(",") if p]
    try:
        values = np.array([float(p) for p in parts])
    except ValueError:
        raise SystemExit(f"error: {flag} wants three numbers DX,DY,DZ in mm, got {text!r}") from None
    if values.shape != (3,) or not np.all(np.isfinite(values)):
        raise SystemExit(f"error: {flag} wants three numbers DX,DY,DZ in mm, got {text!r}")
    return values
