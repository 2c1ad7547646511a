"""The ego car: a PyBullet multibody built from primitives, driven by ``(steer, throttle_brake)``.

Why a hand-built multibody and not the racecar URDF: the URDF costs ~4x more per physics step;
a box chassis and four sphere wheels is all a flat road needs.

Conventions
-----------
* World: x/y is the ground plane, z is up. ``yaw`` is measured counter-clockwise from +x.
* Body frame (base link = chassis centre of mass): +x forward, +y left, +z up.
* Control ``u = (steer, throttle_brake)``, both in [-1, 1]:
  ``steer > 0`` turns LEFT (yaw increases when driving forward);
  ``throttle_brake > 0`` is throttle, ``< 0`` is brake. The brake only ever slows the wheels towards
  zero spin, so it never reverses the car; there is no reverse gear.
* ``steer_angle`` is the angle of the *inner* front wheel (the one on the inside of the turn), which
  is the largest wheel angle; the outer wheel follows Ackermann geometry (smaller angle) so the
  four tyres agree on one turning centre instead of scrubbing. At full lock the inner wheel sits
  exactly at ``max_steer_angle``. :func:`bicycle_steer_angle` converts to the single-track
  (bicycle-model) angle a planner would use; for small angles the two are nearly equal.

Mechanics
---------
* Chassis: a box ``length x width x height`` carrying ``mass - 4 * wheel_mass``, its bottom
  :data:`GROUND_CLEARANCE` above the ground; no suspension (the road is a flat plane).
* Front wheels: chassis -> steering knuckle (hinge about z, position motor) -> wheel (hinge about y).
  Rear wheels: chassis -> wheel (hinge about y).
* Wheels collide as spheres of ``wheel_radius``, drawn as cylinders. Measured against cylinder
  collision shapes: same cost (~0.1 ms per tick) and stability on a plane; the sphere wins on
  simplicity: its one contact is always straight under the hub whatever the roll, and it needs no
  shape rotation.
* Drive: all-wheel drive, :data:`DRIVE_FRONT_SHARE` of the torque to the front axle (with
  grip-until-the-limit tyres, rear-wheel drive spins out under power in a corner far more easily).
  Each wheel's velocity motor aims at the rev limit with its force capped at its torque share, so
  it acts as a torque source that PyBullet keeps between steps (a TORQUE_CONTROL torque would have
  to be re-sent every sub-step). The total is ``throttle * min(max_drive_torque, max_power / omega)``
  with ``omega = speed / wheel_radius`` taken once per tick (wheel spin is not modelled in the cap).
* Brake: the same motors aiming at zero wheel spin with force = brake torque share
  (:data:`BRAKE_FRONT_SHARE` front); a zero-spin target also holds the car still once stopped.
* Aero drag ``drag_coefficient * v * |v|`` and rolling resistance ``rolling_resistance * m * g``
  act on the chassis as one body-frame force, re-applied each physics sub-step (PyBullet clears
  external forces after every step).
* Tyres: Coulomb friction ``tyre_friction * ground friction`` at each wheel contact (no slip-angle
  model: grip is perfect up to the friction limit). No rolling/spinning friction: Bullet's rolling
  friction reproduces rolling resistance but makes a car at rest creep; anisotropic friction only
  tilts the friction directions, so it is not used either.
* A braked car at rest creeps by < 0.2 mm/s (residual of the iterative contact solver), i.e. well
  under 1 cm per minute; holding the wheels with position motors instead pulls the car backwards.

Determinism
-----------
``reset`` rewrites every piece of state the car has (base pose and velocity, all joint positions and
speeds, all motor commands, the cached resistive force). PyBullet keeps the wheel-ground contact
points across a reset, but its multibody contact solver does not warm-start from them, so an
episode is bit-for-bit the same whatever ran before it in the client (tests/test_vehicle.py checks
this, including a previous episode that ended at rest on the very spot), and no body needs to be
re-created (that would cost ~1.8 ms and change ``body_id``; ``reset`` costs ~13 µs).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from moddec.common.sim.bullet import p

from moddec.common.config import SimConfig, VehicleModel

GROUND_CLEARANCE = 0.15
"""Gap between the chassis box bottom and the ground, m (sets the centre-of-mass height)."""

KNUCKLE_MASS = 1.0
"""Mass of each steering knuckle link, kg (taken from the chassis; the link has no shape)."""

KNUCKLE_INERTIA = 0.05
"""Principal inertia of a knuckle, kg·m² (PyBullet gives a shapeless link zero inertia)."""

DRIVE_FRONT_SHARE = 0.4
"""Fraction of drive torque sent to the front axle (0 would be rear-wheel drive)."""

BRAKE_FRONT_SHARE = 0.65
"""Fraction of brake torque on the front axle; front bias keeps the rear from locking first."""

REV_LIMIT_SPEED = 100.0
"""Ground speed, m/s, at which the drive motors stop pushing (an unreachable 'rev limiter')."""

MAX_JOINT_VELOCITY = 1000.0
"""PyBullet clamps every joint speed to 100 rad/s by default, which would cap wheel spin
(~33 m/s for a 0.33 m wheel); lift it well above ``REV_LIMIT_SPEED / wheel_radius``."""

STEER_MOTOR_FORCE = 20_000.0
"""Steering motor torque cap, N·m: stiff enough that tyre forces cannot back-drive the wheels."""

STEER_POSITION_GAIN = 1.0
"""1 = dead-beat: the motor removes the whole steering error in one physics step, limited by
maxVelocity = max_steer_rate, so the wheel reaches each tick's rate-limited target by the tick's end."""

ROLLING_SMOOTH_SPEED = 0.5
"""Below this speed (m/s) rolling resistance fades linearly to zero, so it never pushes a car at
rest and never chatters around v = 0."""

MIN_POWER_OMEGA = 1.0
"""Wheel speed (rad/s) under which the power cap is not applied (avoids dividing by ~0)."""

CHASSIS_COLOR = (0.15, 0.35, 0.8, 1.0)
WHEEL_COLOR = (0.1, 0.1, 0.1, 1.0)

# link indices of the multibody built in EgoVehicle._build (PyBullet numbers links from 0)
_STEER_FL, _WHEEL_FL, _STEER_FR, _WHEEL_FR, _WHEEL_RL, _WHEEL_RR = range(6)
_WHEELS = (_WHEEL_FL, _WHEEL_FR, _WHEEL_RL, _WHEEL_RR)
_STEERS = (_STEER_FL, _STEER_FR)


@dataclass(frozen=True, slots=True)
class VehicleState:
    """Kinematic snapshot of the ego chassis (world frame unless stated)."""

    x: float
    y: float
    z: float
    yaw: float  # rad, counter-clockwise from +x, in (-pi, pi]
    speed: float  # signed longitudinal speed along the heading, m/s
    vx: float
    vy: float
    lateral_speed: float  # along the body +y (left), m/s
    yaw_rate: float  # rad/s, positive = turning left
    steer_angle: float  # commanded inner-front-wheel angle, rad, positive = left
    roll: float
    pitch: float


def bicycle_steer_angle(model: VehicleModel, steer_angle: float) -> float:
    """Single-track angle equivalent to an inner-wheel angle: the same turning centre.

    With Ackermann steering the rear-axle turning radius is ``R = L / tan(inner) + track / 2``
    and the bicycle angle is ``atan(L / R)``.
    """
    if steer_angle == 0.0:
        return 0.0
    t = math.tan(abs(steer_angle))
    angle = math.atan(t / (1.0 + 0.5 * model.track / model.wheelbase * t))
    return math.copysign(angle, steer_angle)


def _outer_wheel_angle(model: VehicleModel, inner: float) -> float:
    """Ackermann: both front wheel axes meet the rear axle line in one point."""
    if inner == 0.0:
        return 0.0
    t = math.tan(abs(inner))
    return math.copysign(math.atan(t / (1.0 + model.track / model.wheelbase * t)), inner)


def create_ground(client: int, friction: float = 1.0) -> int:
    """A static infinite plane at z = 0; no visual (the road meshes are drawn by the renderer)."""
    shape = p.createCollisionShape(p.GEOM_PLANE, physicsClientId=client)
    ground = p.createMultiBody(0.0, shape, -1, (0.0, 0.0, 0.0), physicsClientId=client)
    p.changeDynamics(ground, -1, lateralFriction=friction, rollingFriction=0.0, spinningFriction=0.0,
                     restitution=0.0, physicsClientId=client)
    return ground


def _check_control(name: str, value: object) -> float:
    try:
        v = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a number, got {value!r}") from None
    if not math.isfinite(v):
        raise ValueError(f"{name} must be finite, got {v}")
    if not -1.0 <= v <= 1.0:
        raise ValueError(f"{name} must be in [-1, 1], got {v}")
    return v


class EgoVehicle:
    """One ego car in one PyBullet client. See the module docstring for conventions."""

    def __init__(self, client: int, model: VehicleModel, sim: SimConfig) -> None:
        self._client = client
        self._model = model
        self._max_steer_step = model.max_steer_rate * sim.tick
        self._rolling_force = model.rolling_resistance * model.mass * sim.gravity
        self._chassis_z = GROUND_CLEARANCE + 0.5 * model.height  # centre of the box = base frame
        self._shapes = self._create_shapes()
        self._body = self._build()
        self._steer_angle = 0.0
        self._force = (0.0, 0.0, 0.0)  # body-frame resistive force applied in before_substep
        self._sent_steer: float | None = None  # last motor commands, to skip re-sending equal ones
        self._sent_wheels: tuple[float, float, float] | None = None
        self.reset(0.0, 0.0, 0.0, 0.0)

    # -- construction -------------------------------------------------------------------------

    def _create_shapes(self) -> tuple[int, int, int, int]:
        m, c = self._model, self._client
        half = (0.5 * m.length, 0.5 * m.width, 0.5 * m.height)
        chassis_col = p.createCollisionShape(p.GEOM_BOX, halfExtents=half, physicsClientId=c)
        chassis_vis = p.createVisualShape(p.GEOM_BOX, halfExtents=half, rgbaColor=CHASSIS_COLOR,
                                          physicsClientId=c)
        wheel_col = p.createCollisionShape(p.GEOM_SPHERE, radius=m.wheel_radius, physicsClientId=c)
        # a cylinder's axis is its local z; turn it onto the wheel's spin axis (y)
        wheel_vis = p.createVisualShape(p.GEOM_CYLINDER, radius=m.wheel_radius, length=0.25,
                                        rgbaColor=WHEEL_COLOR,
                                        visualFrameOrientation=p.getQuaternionFromEuler((math.pi / 2, 0, 0)),
                                        physicsClientId=c)
        return chassis_col, chassis_vis, wheel_col, wheel_vis

    def _build(self) -> int:
        m, c = self._model, self._client
        chassis_col, chassis_vis, wheel_col, wheel_vis = self._shapes
        chassis_mass = m.mass - 4.0 * m.wheel_mass - 2.0 * KNUCKLE_MASS
        if chassis_mass <= 0.0:
            raise ValueError(f"vehicle {m.name!r}: wheels ({m.wheel_mass} kg each) outweigh the car ({m.mass} kg)")
        xf, xr = 0.5 * m.wheelbase, -0.5 * m.wheelbase
        yl, yr = 0.5 * m.track, -0.5 * m.track
        zw = m.wheel_radius - self._chassis_z  # wheel centre height in the chassis frame
        origin = (0.0, 0.0, 0.0)
        # parent indices: 0 = chassis, k = link k-1
        links = (  # (mass, collision, visual, position in parent, parent, axis)
            (KNUCKLE_MASS, -1, -1, (xf, yl, zw), 0, (0, 0, 1)),
            (m.wheel_mass, wheel_col, wheel_vis, origin, 1, (0, 1, 0)),
            (KNUCKLE_MASS, -1, -1, (xf, yr, zw), 0, (0, 0, 1)),
            (m.wheel_mass, wheel_col, wheel_vis, origin, 3, (0, 1, 0)),
            (m.wheel_mass, wheel_col, wheel_vis, (xr, yl, zw), 0, (0, 1, 0)),
            (m.wheel_mass, wheel_col, wheel_vis, (xr, yr, zw), 0, (0, 1, 0)),
        )
        n = len(links)
        body = p.createMultiBody(
            chassis_mass, chassis_col, chassis_vis, (0.0, 0.0, self._chassis_z), (0, 0, 0, 1),
            linkMasses=[link[0] for link in links],
            linkCollisionShapeIndices=[link[1] for link in links],
            linkVisualShapeIndices=[link[2] for link in links],
            linkPositions=[link[3] for link in links],
            linkOrientations=[(0, 0, 0, 1)] * n,
            linkInertialFramePositions=[origin] * n,
            linkInertialFrameOrientations=[(0, 0, 0, 1)] * n,
            linkParentIndices=[link[4] for link in links],
            linkJointTypes=[p.JOINT_REVOLUTE] * n,
            linkJointAxis=[link[5] for link in links],
            physicsClientId=c,
        )
        p.changeDynamics(body, -1, linearDamping=0.0, angularDamping=0.0, maxJointVelocity=MAX_JOINT_VELOCITY,
                         physicsClientId=c)
        for link in _STEERS:
            p.changeDynamics(body, link, linearDamping=0.0, angularDamping=0.0, jointDamping=0.0,
                             localInertiaDiagonal=(KNUCKLE_INERTIA,) * 3, physicsClientId=c)
        for link in _WHEELS:
            p.changeDynamics(body, link, lateralFriction=m.tyre_friction, rollingFriction=0.0,
                             spinningFriction=0.0, restitution=0.0, linearDamping=0.0, angularDamping=0.0,
                             jointDamping=0.0, physicsClientId=c)
        return body

    # -- public API -----------------------------------------------------------------------------

    @property
    def model(self) -> VehicleModel:
        return self._model

    @property
    def body_id(self) -> int:
        return self._body

    def remove(self) -> None:
        """Take the car out of the scene (a new episode may draw another vehicle model)."""
        p.removeBody(self._body, physicsClientId=self._client)

    def reset(self, x: float, y: float, yaw: float, speed: float) -> None:
        """Put the car on the ground at a pose, rolling forward at ``speed`` m/s."""
        for name, value in (("x", x), ("y", y), ("yaw", yaw), ("speed", speed)):
            if not math.isfinite(value):
                raise ValueError(f"reset {name} must be finite, got {value}")
        if speed < 0.0:
            raise ValueError(f"reset speed must be >= 0 (there is no reverse), got {speed}")
        c, b = self._client, self._body
        cy, sy = math.cos(yaw), math.sin(yaw)
        orientation = (0.0, 0.0, math.sin(0.5 * yaw), math.cos(0.5 * yaw))
        p.resetBasePositionAndOrientation(b, (x, y, self._chassis_z), orientation, physicsClientId=c)
        p.resetBaseVelocity(b, (speed * cy, speed * sy, 0.0), (0.0, 0.0, 0.0), physicsClientId=c)
        spin = speed / self._model.wheel_radius
        for link in _STEERS:
            p.resetJointState(b, link, 0.0, 0.0, physicsClientId=c)
        for link in _WHEELS:
            p.resetJointState(b, link, 0.0, spin, physicsClientId=c)
        self._steer_angle = 0.0
        self._force = (0.0, 0.0, 0.0)
        self._sent_steer = self._sent_wheels = None
        self._command_steering(0.0)
        self._command_wheels(0.0, 0.0, 0.0)

    def apply_control(self, steer: float, throttle_brake: float) -> None:
        """Set steering, drive/brake torques and resistive forces for the next tick.

        Raises ``ValueError`` (before touching anything) for a non-number, NaN/inf or a value
        outside [-1, 1].
        """
        steer = _check_control("steer", steer)
        throttle_brake = _check_control("throttle_brake", throttle_brake)
        m = self._model
        target = steer * m.max_steer_angle
        step = self._max_steer_step
        angle = self._steer_angle + min(step, max(-step, target - self._steer_angle))
        angle = min(m.max_steer_angle, max(-m.max_steer_angle, angle))
        self._steer_angle = angle
        self._command_steering(angle)

        (vx, vy, _), _ = p.getBaseVelocity(self._body, physicsClientId=self._client)
        _, (qx, qy, qz, qw) = p.getBasePositionAndOrientation(self._body, physicsClientId=self._client)
        fx, fy = 1.0 - 2.0 * (qy * qy + qz * qz), 2.0 * (qx * qy + qw * qz)  # body +x in world
        lx, ly = 2.0 * (qx * qy - qw * qz), 1.0 - 2.0 * (qx * qx + qz * qz)  # body +y in world
        v_long, v_lat = vx * fx + vy * fy, vx * lx + vy * ly

        if throttle_brake > 0.0:
            omega = abs(v_long) / m.wheel_radius
            torque = m.max_drive_torque
            if omega > MIN_POWER_OMEGA:
                torque = min(torque, m.max_power / omega)
            torque *= throttle_brake
            self._command_wheels(REV_LIMIT_SPEED / m.wheel_radius, torque * DRIVE_FRONT_SHARE,
                                 torque * (1.0 - DRIVE_FRONT_SHARE))
        elif throttle_brake < 0.0:
            torque = -throttle_brake * m.max_brake_torque
            self._command_wheels(0.0, torque * BRAKE_FRONT_SHARE, torque * (1.0 - BRAKE_FRONT_SHARE))
        else:
            self._command_wheels(0.0, 0.0, 0.0)

        # resistive force in the body frame: aero drag on the horizontal velocity, rolling
        # resistance along the heading (the tyres already resist sideways motion)
        v_abs = math.hypot(v_long, v_lat)
        drag = m.drag_coefficient * v_abs
        rolling = self._rolling_force * v_long / max(abs(v_long), ROLLING_SMOOTH_SPEED)
        self._force = (-drag * v_long - rolling, -drag * v_lat, 0.0)

    def before_substep(self) -> None:
        """Re-apply the resistive force: PyBullet clears external forces after every step."""
        if self._force[0] != 0.0 or self._force[1] != 0.0:
            p.applyExternalForce(self._body, -1, self._force, (0.0, 0.0, 0.0), p.LINK_FRAME,
                                 physicsClientId=self._client)

    def state(self) -> VehicleState:
        """Pose and velocities of the chassis centre (the box centre, midway between the axles)."""
        c, b = self._client, self._body
        (x, y, z), (qx, qy, qz, qw) = p.getBasePositionAndOrientation(b, physicsClientId=c)
        (vx, vy, vz), (_, _, wz) = p.getBaseVelocity(b, physicsClientId=c)
        fx, fy, fz = 1.0 - 2.0 * (qy * qy + qz * qz), 2.0 * (qx * qy + qw * qz), 2.0 * (qx * qz - qw * qy)
        lx, ly, lz = 2.0 * (qx * qy - qw * qz), 1.0 - 2.0 * (qx * qx + qz * qz), 2.0 * (qy * qz + qw * qx)
        return VehicleState(
            x=x, y=y, z=z,
            yaw=math.atan2(fy, fx),
            speed=vx * fx + vy * fy + vz * fz,
            vx=vx, vy=vy,
            lateral_speed=vx * lx + vy * ly + vz * lz,
            yaw_rate=wz,
            steer_angle=self._steer_angle,
            roll=math.atan2(2.0 * (qw * qx + qy * qz), 1.0 - 2.0 * (qx * qx + qy * qy)),
            pitch=math.asin(max(-1.0, min(1.0, -fz))),
        )

    # -- helpers --------------------------------------------------------------------------------

    def _command_steering(self, inner: float) -> None:
        if inner == self._sent_steer:
            return
        self._sent_steer = inner
        outer = _outer_wheel_angle(self._model, inner)
        left, right = (inner, outer) if inner >= 0.0 else (outer, inner)
        for link, angle in ((_STEER_FL, left), (_STEER_FR, right)):
            p.setJointMotorControl2(self._body, link, p.POSITION_CONTROL, targetPosition=angle,
                                    force=STEER_MOTOR_FORCE, positionGain=STEER_POSITION_GAIN, velocityGain=1.0,
                                    maxVelocity=self._model.max_steer_rate, physicsClientId=self._client)

    def _command_wheels(self, target_omega: float, front_torque: float, rear_torque: float) -> None:
        """Velocity motors on the four wheels; force 0 lets a wheel roll freely."""
        command = (target_omega, front_torque, rear_torque)
        if command == self._sent_wheels:
            return
        self._sent_wheels = command
        f, r = 0.5 * front_torque, 0.5 * rear_torque
        p.setJointMotorControlArray(self._body, _WHEELS, p.VELOCITY_CONTROL,
                                    targetVelocities=(target_omega,) * 4, forces=(f, f, r, r),
                                    physicsClientId=self._client)
