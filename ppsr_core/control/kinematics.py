"""Vectorised forward kinematics of one frame over a whole recorded trajectory.

The learner needs the needle tip at every sample of an iteration (8,000 samples for the paper
scenario) to report tip errors. Calling pinocchio once per sample costs more than the whole
closed-loop step budget, so :class:`BatchFrameFK` walks the kinematic chain once with numpy,
for all samples at the same time, from the model's own joint placements and joint axes. It is
checked against pinocchio (``check_against_pinocchio``, and in the tests).
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from ppsr_core.errors import InvalidInputError


def _skew(a: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])


class BatchFrameFK:
    """Position of one frame for many configurations at once.

    Args:
        model: The pinocchio model (1-DOF revolute and prismatic joints on the frame's chain).
        frame_name: The frame whose origin is wanted (e.g. ``"needle_tip"``).

    Raises:
        InvalidInputError: Unknown frame, or a joint on the chain that is not 1-DOF
            revolute/prismatic.
    """

    def __init__(self, model: pin.Model, frame_name: str) -> None:
        if not model.existFrame(frame_name):
            raise InvalidInputError(f"unknown frame {frame_name!r}", frame=frame_name)
        self.nq = int(model.nq)
        fid = model.getFrameId(frame_name)
        frame = model.frames[fid]
        chain: list[int] = []
        j = int(frame.parentJoint)
        while j > 0:
            chain.append(j)
            j = int(model.parents[j])
        chain.reverse()
        data = model.createData()
        q0 = pin.neutral(model)
        pin.computeJointJacobians(model, data, q0)
        self._steps: list[tuple[np.ndarray, np.ndarray, int, bool, np.ndarray]] = []
        for jid in chain:
            jm = model.joints[jid]
            if jm.nq != 1 or jm.nv != 1:
                raise InvalidInputError(
                    f"joint {model.names[jid]!r} is not a 1-DOF joint", joint=model.names[jid]
                )
            s = pin.getJointJacobian(model, data, jid, pin.ReferenceFrame.LOCAL)[:, jm.idx_v]
            lin, ang = s[:3], s[3:]
            revolute = bool(np.linalg.norm(ang) > 0.5)
            axis = ang if revolute else lin
            if not np.isclose(np.linalg.norm(axis), 1.0) or (
                np.linalg.norm(lin if revolute else ang) > 1e-12
            ):
                raise InvalidInputError(
                    f"joint {model.names[jid]!r} is neither revolute nor prismatic",
                    joint=model.names[jid],
                )
            placement = model.jointPlacements[jid]
            self._steps.append(
                (
                    np.array(placement.rotation),
                    np.array(placement.translation),
                    int(jm.idx_q),
                    revolute,
                    np.array(axis),
                )
            )
        self._frame_translation = np.array(frame.placement.translation)
        self._model = model

    def positions(self, q: np.ndarray) -> np.ndarray:
        """Frame origins for every configuration.

        Args:
            q: Configurations, shape (M, nq) or (nq,).

        Returns:
            Positions in the model's world frame, shape (M, 3) (or (3,) for one q) [m].
        """
        qa = np.asarray(q, dtype=float)
        single = qa.ndim == 1
        qa = np.atleast_2d(qa)
        if qa.shape[1] != self.nq:
            raise InvalidInputError(f"q needs {self.nq} columns, got {qa.shape[1]}")
        m = qa.shape[0]
        # Rotations kept as (3, 3, M): every product is one einsum over the sample axis.
        rot = np.broadcast_to(np.eye(3)[:, :, None], (3, 3, m))
        pos = np.zeros((3, m))
        for r_pl, p_pl, iq, revolute, axis in self._steps:
            pos = pos + np.einsum("ijn,j->in", rot, p_pl)
            theta = qa[:, iq]
            if revolute:
                k = _skew(axis)
                # r_pl @ Rodrigues(axis, theta) = r_pl + sin r_pl K + (1 - cos) r_pl K^2
                e = (
                    r_pl[:, :, None]
                    + np.sin(theta) * (r_pl @ k)[:, :, None]
                    + (1.0 - np.cos(theta)) * (r_pl @ k @ k)[:, :, None]
                )
                rot = np.einsum("ijn,jkn->ikn", rot, e)
            else:
                rot = np.einsum("ijn,jk->ikn", rot, r_pl)
                pos = pos + np.einsum("ijn,j->in", rot, axis) * theta
        out = (pos + np.einsum("ijn,j->in", rot, self._frame_translation)).T
        return out[0] if single else out

    def check_against_pinocchio(
        self, frame_name: str, q: np.ndarray, tol_m: float = 1e-10
    ) -> float:
        """Largest difference to ``pin.updateFramePlacement`` over the rows of q [m].

        Raises:
            InvalidInputError: If it exceeds ``tol_m``.
        """
        qa = np.atleast_2d(np.asarray(q, dtype=float))
        data = self._model.createData()
        fid = self._model.getFrameId(frame_name)
        ref = np.empty((qa.shape[0], 3))
        for i, qi in enumerate(qa):
            pin.framesForwardKinematics(self._model, data, qi)
            ref[i] = data.oMf[fid].translation
        err = float(np.abs(self.positions(qa) - ref).max())
        if err > tol_m:
            raise InvalidInputError(
                f"batch FK of {frame_name} differs from pinocchio by {err:.3g} m", error_m=err
            )
        return err
