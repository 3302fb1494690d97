"""A scripted expert for LIBERO-Spatial: reads object poses from the simulator and solves every task.

It is a closed-loop state machine over the gripper's *grip site* (the frame the OSC controller moves):

``approach`` (8 cm above a rim point, fingers across the wall) → ``descend`` (to 2.2 cm below the rim top) →
``close`` (9 steps) → ``lift`` (10 cm; a finger opening below 1.5 mm means the grasp missed: try the next rim
point) → ``carry`` (bowl bottom ≥ 7 cm above the plate, leading a moving plate by 3 steps of its velocity) →
``lower`` (until the bowl is 1.2 cm above its resting height on the plate) → ``release`` (6 steps) → ``retreat``.

The bowl (~10 cm) is wider than the gripper opening (7.8 cm), so the expert pinches the rim wall: one finger
inside, one outside. Rim points come from the bowl's wall geometry in its current pose (a bowl resting on the
ramekin is tilted), ranked by distance to the robot; a point is usable when vertical rays where the open fingers come
down meet nothing above the finger tips (the cabinet top overhangs the drawer bowl's far rim). The bowl can
still be settling or get nudged, so the chosen point is re-read from the simulator every step. At reset the
expert rehearses a few rim points spread around the bowl from a saved state (then restores it exactly) and
starts with one that held; a descent that stalls or a missed grasp moves on to another point.

Controller facts used (measured on this sim): a held translation action ``a`` moves the hand ≈ 12.5·a mm per
step; a rotation action ≈ 0.125 rad per step per unit; actions are clipped to [−1, 1].
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np

from eval_libero.sim.env import LiberoSpatialEnv

__all__ = ["ExpertPhase", "GraspCandidate", "ScriptedExpert"]

ExpertPhase = Literal["approach", "descend", "close", "lift", "carry", "lower", "release", "retreat"]

_MM_PER_UNIT = 0.0125  # m per step per unit of translation action
_RAD_PER_UNIT = 0.125  # rad per step per unit of rotation action
_GAIN = 0.35  # fraction of the position error commanded per step
_CAP_FREE = 0.011  # m per step when moving freely
_CAP_SLOW = 0.006  # m per step when descending onto the bowl or the plate
_PREGRASP_ABOVE_RIM = 0.08  # m, hover height above the rim point before descending
_GRASP_BELOW_RIM = 0.022  # m, grip site below the rim top when closing
_LIFT = 0.10  # m, lift after grasping
_CARRY_CLEARANCE = 0.07  # m, bowl bottom above its resting height on the plate while carrying
_RELEASE_ABOVE_REST = 0.012  # m, bowl bottom above its resting height when opening
_CLOSE_STEPS = 9  # control steps the gripper closes
_OPEN_STEPS = 6  # control steps the gripper opens
_LEAD_STEPS = 3  # aim at where a moving plate will be this many steps ahead
_REHEARSAL_STEPS = 110  # control steps a grasp rehearsal may take
_STALL_STEPS = 5  # a descent that gains < 2 mm over this many calls is blocked
_SETTLED_M_PER_STEP = 0.0005  # descend only once the bowl moves less than this per step
_HOLDING_MIN_FINGER = 0.0015  # finger joint position (m) above which the fingers hold the wall
_WALL_HALF_HEIGHT = (0.015, 0.025)  # the bowl's upper wall geoms have this half height (m)
_FINGER_HALF_SPAN = 0.047  # open finger distance from the grip site along the closing axis (m)
_FINGER_TIP_BELOW_SITE = 0.011  # finger tips sit this far below the grip site (m)
_ROBOT_BASE_XY = np.array([-0.66, 0.0])
_BOWL = "akita_black_bowl_1"
_PLATE = "plate_1"
_BOWL_ON_PLATE_DZ = 0.005  # bowl origin height above the plate origin when resting on it (m), measured


@dataclass(frozen=True)
class GraspCandidate:
    """A rim point to pinch, as read at one instant.

    Attributes:
        geom: MuJoCo id of the bowl's wall geom (the expert re-reads its pose every step: the bowl can slide).
        rim_top: world position of the rim top there, metres, shape (3,).
        radial: outward horizontal unit vector from the bowl axis through that point, shape (2,).
    """

    geom: int
    rim_top: np.ndarray
    radial: np.ndarray


def _spread(candidates: list[GraspCandidate], count: int) -> list[GraspCandidate]:
    """Up to ``count`` candidates in rank order, each at least 40° around the rim from those already taken."""
    taken: list[GraspCandidate] = []
    for cand in candidates:
        if all(float(cand.radial @ t.radial) < math.cos(math.radians(40)) for t in taken):
            taken.append(cand)
        if len(taken) == count:
            break
    return taken


def _axis_angle(rot: np.ndarray) -> np.ndarray:
    """Rotation vector (axis·angle, rad) of a 3×3 rotation matrix."""
    cos = np.clip((np.trace(rot) - 1.0) / 2.0, -1.0, 1.0)
    angle = math.acos(cos)
    if angle < 1e-6:
        return np.zeros(3)
    axis = np.array([rot[2, 1] - rot[1, 2], rot[0, 2] - rot[2, 0], rot[1, 0] - rot[0, 1]])
    norm = np.linalg.norm(axis)
    if norm < 1e-9:  # angle ≈ π: axis from the symmetric part
        sym = (rot + np.eye(3)) / 2.0
        axis = sym[:, int(np.argmax(np.diag(sym)))]
        norm = np.linalg.norm(axis)
    return axis / norm * angle


class ScriptedExpert:
    """Closed-loop scripted expert bound to one :class:`LiberoSpatialEnv`.

    Call :meth:`reset` after each ``env.reset(...)`` and :meth:`act` once per control step.

    Args:
        env: the environment it reads (simulator poses) and, when planning, rehearses grasps in.
        max_attempts: grasp attempts per episode (a missed grasp moves on to the next rim point).
        plan_grasps: rehearse candidate grasps from a saved state at reset and start with one that held.
        max_rehearsals: candidates rehearsed at most per episode.

    Attributes:
        phase: the current state-machine phase.
        attempts: grasp attempts so far this episode.
    """

    def __init__(
        self, env: LiberoSpatialEnv, max_attempts: int = 3, plan_grasps: bool = True, max_rehearsals: int = 6
    ) -> None:
        self.env = env
        self.max_attempts = max_attempts
        self.plan_grasps = plan_grasps
        self.max_rehearsals = max_rehearsals
        self.phase: ExpertPhase = "approach"
        self.attempts = 0
        self._candidates: list[GraspCandidate] = []
        self._grasp: GraspCandidate | None = None
        self._phase_start = 0  # env step at which the timed phase (close / release) began
        self._bowl_offset = np.zeros(3)
        self._prev_plate: np.ndarray | None = None
        self._plate_velocity = np.zeros(2)
        self._heights: list[float] = []
        self._prev_bowl: np.ndarray | None = None
        self._bowl_speed = 0.0
        self._target_yaw_axis = np.array([1.0, 0.0, 0.0])

    # ------------------------------------------------------------------ sim reads
    def _site(self) -> tuple[np.ndarray, np.ndarray]:
        sim = self.env.sim
        sid = sim.model.site_name2id("gripper0_grip_site")
        return np.array(sim.data.site_xpos[sid]), np.array(sim.data.site_xmat[sid]).reshape(3, 3)

    def _body(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        raw = self.env.raw
        bid = raw.obj_body_id[name]
        return np.array(raw.sim.data.body_xpos[bid]), np.array(raw.sim.data.body_xmat[bid]).reshape(3, 3)

    def _finger_opening(self) -> float:
        qpos = self.env.raw_obs["robot0_gripper_qpos"]
        return float(abs(qpos[0]) + abs(qpos[1])) / 2.0

    def _ray_clear(self, point: np.ndarray, bottom_z: float) -> bool:
        """Nothing but the robot in the finger's footprint around ``point`` (x, y) from 6 cm above it down to
        ``bottom_z`` (world z of the finger tip)."""
        import mujoco

        raw = self.env.raw
        model, data = raw.sim.model._model, raw.sim.data._data
        group = np.array([1, 0, 0, 0, 0, 0], dtype=np.uint8)
        geom = np.zeros(1, dtype=np.int32)
        top = float(point[2]) + 0.06
        for dx in (-0.008, 0.0, 0.008):
            for dy in (-0.008, 0.0, 0.008):
                start = np.array([point[0] + dx, point[1] + dy, top])
                dist = mujoco.mj_ray(model, data, start, np.array([0.0, 0.0, -1.0]), group, 1, -1, geom)
                if 0 <= dist < top - bottom_z:
                    name = model.body(model.geom_bodyid[geom[0]]).name
                    if not name.startswith(("robot0", "gripper0")):
                        return False
        return True

    def _read_candidate(self, geom: int) -> GraspCandidate:
        """The rim point above wall geom ``geom`` in the bowl's current pose."""
        data = self.env.sim.data
        centre, rot = self._body(_BOWL)
        half = float(self.env.sim.model.geom_size[geom][2])
        top = np.array(data.geom_xpos[geom]) + rot @ np.array([0.0, 0.0, half])
        radial = top[:2] - centre[:2]
        return GraspCandidate(geom=geom, rim_top=top, radial=radial / max(float(np.linalg.norm(radial)), 1e-9))

    def grasp_candidates(self) -> list[GraspCandidate]:
        """Usable rim points of the bowl, best first (nearest the robot base, fingers unobstructed)."""
        raw = self.env.raw
        model = raw.sim.model
        bowl_body = raw.obj_body_id[_BOWL]
        centre, rot = self._body(_BOWL)
        found: list[tuple[float, GraspCandidate]] = []
        for g in range(model.ngeom):
            if model.geom_bodyid[g] != bowl_body:
                continue
            half = float(model.geom_size[g][2])
            local = np.array(model.geom_pos[g])
            if not (_WALL_HALF_HEIGHT[0] <= half <= _WALL_HALF_HEIGHT[1]) or np.hypot(*local[:2]) < 0.04:
                continue
            cand = self._read_candidate(g)
            top, radial = cand.rim_top, cand.radial
            tip_z = top[2] - _GRASP_BELOW_RIM - _FINGER_TIP_BELOW_SITE - 0.005
            inner, outer = top.copy(), top.copy()
            inner[:2] -= radial * _FINGER_HALF_SPAN
            outer[:2] += radial * _FINGER_HALF_SPAN
            if not (self._ray_clear(outer, tip_z) and self._ray_clear(inner, tip_z)):
                continue
            found.append((float(np.linalg.norm(top[:2] - _ROBOT_BASE_XY)), cand))
        found.sort(key=lambda item: item[0])
        return [c for _, c in found]

    # ------------------------------------------------------------------ control
    def reset(self) -> None:
        """Start a new episode (call after ``env.reset``); with ``plan_grasps`` rehearses grasps first."""
        self.phase = "approach"
        self.attempts = 0
        self._phase_start = 0  # env step at which the timed phase (close / release) began
        self._prev_plate = None
        self._prev_bowl, self._bowl_speed = None, 0.0
        self._plate_velocity = np.zeros(2)
        self._candidates = self.grasp_candidates()
        if self.plan_grasps:
            self._candidates = self._rehearsed(self._candidates)
        self._next_grasp()

    def _rehearsed(self, candidates: list[GraspCandidate]) -> list[GraspCandidate]:
        """Reorder ``candidates`` so the first is one that held the bowl in a rehearsal.

        Each rehearsal runs approach → lift from a saved simulator state with the target frozen, then restores
        that state exactly: it costs wall time, not episode steps.
        """
        env = self.env
        snapshot = env.save_state()
        try:
            for cand in _spread(candidates, self.max_rehearsals):
                env.target = None
                self.attempts, self.phase, self._phase_start = 0, "approach", 0
                self._prev_bowl, self._bowl_speed = None, 0.0
                self._grasp = None
                self._candidates = [cand]
                self._next_grasp()
                held = False
                for _ in range(_REHEARSAL_STEPS):
                    env.step(self.act())
                    if self.phase == "carry":
                        held = self._finger_opening() >= _HOLDING_MIN_FINGER
                        break
                    if self.attempts > 1:
                        break
                env.restore_state(snapshot)
                if held:
                    return [cand, *(c for c in candidates if c is not cand)]
        finally:
            env.restore_state(snapshot)
            self.phase, self.attempts, self._phase_start, self._prev_plate = "approach", 0, 0, None
            self._prev_bowl, self._bowl_speed = None, 0.0
        return candidates

    def _next_grasp(self) -> None:
        if not self._candidates:
            self._candidates = self.grasp_candidates()
        if self._candidates:
            # spread retries around the rim: take the best, then drop its neighbours
            self._grasp = self._candidates[0]
            self._candidates = [
                c for c in self._candidates[1:] if np.linalg.norm(c.rim_top[:2] - self._grasp.rim_top[:2]) > 0.03
            ]
        else:  # every rim point looks blocked: take the wall point nearest the robot anyway
            bowl_body = self.env.raw.obj_body_id[_BOWL]
            model = self.env.sim.model
            walls = [
                g for g in range(model.ngeom)
                if model.geom_bodyid[g] == bowl_body
                and _WALL_HALF_HEIGHT[0] <= float(model.geom_size[g][2]) <= _WALL_HALF_HEIGHT[1]
            ]
            reads = [self._read_candidate(g) for g in walls]
            self._grasp = min(reads, key=lambda c: float(np.linalg.norm(c.rim_top[:2] - _ROBOT_BASE_XY)))
        self.attempts += 1

    def _retry(self) -> None:
        """Give up the current rim point: re-read the bowl's pose and approach the next one."""
        previous = self._grasp
        self._candidates = [
            c for c in self.grasp_candidates()
            if previous is None or float(c.radial @ previous.radial) < math.cos(math.radians(40))
        ]
        self._next_grasp()
        self.phase = "approach"

    def _rotation_action(self, site_rot: np.ndarray) -> tuple[np.ndarray, float]:
        """Rotation action toward fingers-down with the closing axis along the grasp's radial; and the error (rad)."""
        x_axis = self._target_yaw_axis
        if float(x_axis @ site_rot[:, 0]) < 0:  # the gripper is symmetric: turn the short way
            x_axis = -x_axis
        z_axis = np.array([0.0, 0.0, -1.0])
        y_axis = np.cross(z_axis, x_axis)
        target = np.stack([x_axis, y_axis, z_axis], axis=1)
        err = _axis_angle(target @ site_rot.T)
        return np.clip(_GAIN * err / _RAD_PER_UNIT, -1.0, 1.0), float(np.linalg.norm(err))

    @staticmethod
    def _translation_action(err: np.ndarray, cap: float) -> np.ndarray:
        step = _GAIN * err
        norm = float(np.linalg.norm(step))
        if norm > cap:
            step = step * (cap / norm)
        return np.clip(step / _MM_PER_UNIT, -1.0, 1.0)

    def _track_plate(self) -> np.ndarray:
        plate, _ = self._body(_PLATE)
        if self._prev_plate is not None:
            self._plate_velocity = plate[:2] - self._prev_plate[:2]
        self._prev_plate = plate
        return plate

    def act(self) -> np.ndarray:
        """The action for this control step, shape (7,), in [−1, 1]."""
        pos, rot = self._site()
        plate = self._track_plate()
        bowl, _ = self._body(_BOWL)
        if self._prev_bowl is not None:
            self._bowl_speed = float(np.linalg.norm(bowl - self._prev_bowl))
        self._prev_bowl = bowl
        assert self._grasp is not None
        if self.phase in ("approach", "descend"):  # follow the bowl while it settles or gets nudged
            self._grasp = self._read_candidate(self._grasp.geom)
        radial = self._grasp.radial
        self._target_yaw_axis = np.array([radial[0], radial[1], 0.0])
        grasp_point = self._grasp.rim_top.copy()
        grasp_point[2] -= _GRASP_BELOW_RIM
        gripper = -1.0
        cap = _CAP_FREE
        rot_action, rot_err = self._rotation_action(rot)
        phase = self.phase
        if phase == "approach":
            target = grasp_point + np.array([0.0, 0.0, _GRASP_BELOW_RIM + _PREGRASP_ABOVE_RIM])
            settled = self._bowl_speed < _SETTLED_M_PER_STEP
            if np.linalg.norm(target - pos) < 0.012 and rot_err < 0.08 and settled:
                self.phase, self._heights = "descend", []
        elif phase == "descend":
            target = grasp_point
            cap = _CAP_SLOW
            self._heights.append(float(pos[2]))
            stalled = len(self._heights) > _STALL_STEPS and self._heights[-_STALL_STEPS - 1] - pos[2] < 0.002
            if np.linalg.norm(target - pos) < 0.006:
                self.phase, self._phase_start = "close", self.env.steps
            elif stalled and self.attempts < self.max_attempts:  # a finger rests on something: next rim point
                self._retry()
                target = pos + np.array([0.0, 0.0, 0.03])
        elif phase == "close":
            target, gripper = grasp_point, 1.0
            if self.env.steps - self._phase_start >= _CLOSE_STEPS:
                self.phase = "lift"
                self._bowl_offset = pos - bowl
        elif phase == "lift":
            target, gripper = grasp_point + np.array([0.0, 0.0, _LIFT]), 1.0
            if self._finger_opening() < _HOLDING_MIN_FINGER and self.attempts < self.max_attempts:
                self._retry()
                target, gripper = pos + np.array([0.0, 0.0, 0.03]), -1.0
            elif pos[2] > grasp_point[2] + _LIFT - 0.02:
                self.phase = "carry"
        else:
            gripper = 1.0 if phase in ("carry", "lower") else -1.0
            goal_xy = plate[:2] + _LEAD_STEPS * self._plate_velocity + self._bowl_offset[:2]
            carry_z = plate[2] + _BOWL_ON_PLATE_DZ + _CARRY_CLEARANCE + self._bowl_offset[2]
            release_z = plate[2] + _BOWL_ON_PLATE_DZ + _RELEASE_ABOVE_REST + self._bowl_offset[2]
            if phase == "carry":
                xy_err = np.linalg.norm(goal_xy - pos[:2])
                target = np.array([*goal_xy, max(carry_z, pos[2] if xy_err > 0.05 else carry_z)])
                if xy_err < 0.01:
                    self.phase = "lower"
            elif phase == "lower":
                target, cap = np.array([*goal_xy, release_z]), _CAP_SLOW
                if pos[2] < release_z + 0.004:
                    self.phase, self._phase_start = "release", self.env.steps
            elif phase == "release":
                target = pos.copy()
                if self.env.steps - self._phase_start >= _OPEN_STEPS:
                    self.phase = "retreat"
            else:
                target = pos + np.array([0.0, 0.0, 0.05])
        move = self._translation_action(target - pos, cap)
        if phase in ("close", "release"):
            rot_action = np.zeros(3)
        return np.concatenate([move, rot_action, [gripper]])

    def describe(self) -> dict[str, Any]:
        """Name and parameters, for result logs."""
        return {"policy": "scripted", "max_attempts": self.max_attempts, "plan_grasps": self.plan_grasps}
