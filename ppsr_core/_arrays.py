"""Array helpers shared by the domain modules."""

from __future__ import annotations

import numpy as np


def readonly_copy(a: object) -> np.ndarray:
    """A fresh float64 copy of ``a``, flagged read-only (the house rule for arrays handed out)."""
    out = np.array(a, dtype=np.float64, copy=True)
    out.setflags(write=False)
    return out
