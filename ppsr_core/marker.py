"""Registration marker M: four CT-visible balls rigidly fixed on the needle-actuator housing.

The ball centres are given in the marker frame ``O_M`` (frame ``marker`` in the URDF). The layout
is deliberately non-symmetric and non-coplanar: its six inter-ball distances are all distinct
(37.0, 50.2, 58.8, 68.3, 76.8, 87.7 mm; the closest two differ by 8.4 mm), so CT balls given
in any order can be matched to the model by distances alone, and a 4-point fit is unique.
"""

from __future__ import annotations

import numpy as np

#: Ball centres in the marker frame O_M. Shape: (4, 3) [m]. Read-only.
MARKER_BALLS_M: np.ndarray = np.array(
    [
        [0.000, 0.000, 0.000],
        [0.005, -0.016, 0.033],
        [0.054, -0.027, 0.032],
        [0.027, 0.052, 0.005],
    ]
)
MARKER_BALLS_M.setflags(write=False)

#: Radius of each ball [m] (for meshes and the viewer).
BALL_RADIUS_M: float = 0.005

#: Names of the ball frames in the URDF, in model order.
BALL_FRAME_NAMES: tuple[str, ...] = (
    "marker_ball_1",
    "marker_ball_2",
    "marker_ball_3",
    "marker_ball_4",
)


def marker_balls() -> np.ndarray:
    """A writable copy of the marker model. Shape: (4, 3) [m], frame O_M."""
    return MARKER_BALLS_M.copy()
