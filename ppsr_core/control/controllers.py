"""The two channel controllers (paper section 7), step-wise.

* Arm: torque feedback by computed torque through RNEA on the controller's model,
  ``tau = rnea_ctrl(q, q', q''_d + Kp e + Kd e' + u)``; the carriage row of the RNEA result is
  dropped (the carriage has its own channel); the carriage's reference acceleration is passed
  so the arm torques account for the carriage moving.
* Actuator: PD on the linear-motor carriage with C = G = 0 in the controller (paper):
  ``F = Kp e + Kd e' + u``.

The learning loop (``ilc._FusedLoop``) evaluates exactly these laws in a fused matrix form;
``tests/core/test_control_ilc.py`` checks the two agree to rounding.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pinocchio as pin

from ppsr_core.control.gains import Gains


class DualChannelController:
    """Both channels on the controllers' model.

    Args:
        ctrl_model: The controllers' pinocchio model (7 DOF, possibly perturbed).
    """

    def __init__(self, ctrl_model: Any) -> None:
        self.model = ctrl_model
        self.data = ctrl_model.createData()

    def command(
        self,
        q: np.ndarray,
        v: np.ndarray,
        q_ref: np.ndarray,
        v_ref: np.ndarray,
        a_ref: np.ndarray,
        u: np.ndarray,
        gains: Gains,
    ) -> np.ndarray:
        """Actuation for one control step.

        Args:
            q, v: Measured state, shape (7,).
            q_ref, v_ref, a_ref: Reference position/velocity/acceleration, shape (7,).
            u: Learned feed-forward, shape (7,): arm [rad/s^2], carriage [N].
            gains: Feedback gains (``arm_kp``, ``arm_kd``, ``actuator_kp``, ``actuator_kd``).

        Returns:
            ``[tau_arm (6) [N m], F_carriage [N]]``, shape (7,).
        """
        kp = gains.feedback_kp7()
        kd = gains.feedback_kd7()
        e = q_ref - q
        ed = v_ref - v
        a_cmd = a_ref + kp * e + kd * ed + u
        a_cmd[6] = a_ref[6]
        tau = pin.rnea(self.model, self.data, q, v, a_cmd).copy()
        tau[6] = kp[6] * e[6] + kd[6] * ed[6] + u[6]
        return tau
