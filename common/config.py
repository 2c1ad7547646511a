"""Typed configuration shared by every part of moddec.

All tunable numbers of the simulator live here as pydantic models, so an invalid value is refused
with the name of the field that holds it, and a configuration can be dumped to / loaded from JSON.
Scenario definitions (which use these models) live in ``moddec.common.scenarios``.
"""

from __future__ import annotations

import math

from pydantic import BaseModel, ConfigDict, Field, model_validator


class Frozen(BaseModel):
    """Immutable, strict base: unknown fields are errors, instances are hashable values."""

    model_config = ConfigDict(frozen=True, extra="forbid")


class VehicleModel(Frozen):
    """One car model: geometry, mass and the mechanical limits that cap the controls.

    The paper varied CARLA car models per episode; these presets play that role.
    """

    name: str
    length: float = Field(4.5, gt=1.0, le=20.0, description="chassis length, m")
    width: float = Field(1.8, gt=0.5, le=4.0, description="chassis width, m")
    height: float = Field(0.6, gt=0.1, le=4.0, description="chassis box height, m")
    mass: float = Field(1500.0, gt=100.0, le=40000.0, description="total mass, kg")
    wheelbase: float = Field(2.7, gt=0.5, description="front-to-rear axle distance, m")
    track: float = Field(1.6, gt=0.5, description="left-to-right wheel distance, m")
    wheel_radius: float = Field(0.33, gt=0.1, le=1.0, description="m")
    wheel_mass: float = Field(20.0, gt=0.5, description="kg per wheel")
    max_steer_angle: float = Field(math.radians(35.0), gt=0.0, lt=math.pi / 2, description="front wheel angle at steer=1, rad")
    max_steer_rate: float = Field(math.radians(120.0), gt=0.0, description="front wheel angular rate limit, rad/s")
    max_drive_torque: float = Field(1200.0, gt=0.0, description="total torque at the driven wheels at throttle=1, N·m")
    max_power: float = Field(90_000.0, gt=0.0, description="engine power cap, W (limits torque at speed)")
    max_brake_torque: float = Field(4000.0, gt=0.0, description="total brake torque at brake=1, N·m")
    tyre_friction: float = Field(1.0, gt=0.05, le=2.0, description="lateral friction coefficient")
    drag_coefficient: float = Field(0.4, ge=0.0, description="aero drag, N per (m/s)^2")
    rolling_resistance: float = Field(0.015, ge=0.0, le=0.2, description="fraction of weight")

    @model_validator(mode="after")
    def _fits_inside_chassis(self) -> "VehicleModel":
        if self.wheelbase >= self.length:
            raise ValueError(f"wheelbase ({self.wheelbase}) must be shorter than length ({self.length})")
        if self.track > self.width + 0.2:
            raise ValueError(f"track ({self.track}) must not exceed width ({self.width}) by more than 0.2 m")
        return self


VEHICLE_MODELS: tuple[VehicleModel, ...] = (
    VehicleModel(name="compact", length=4.0, width=1.75, mass=1200.0, wheelbase=2.5, track=1.5,
                 max_drive_torque=1000.0, max_power=70_000.0, max_brake_torque=3400.0),
    VehicleModel(name="sedan", length=4.7, width=1.85, mass=1550.0, wheelbase=2.8, track=1.6,
                 max_drive_torque=1300.0, max_power=110_000.0, max_brake_torque=4400.0),
    VehicleModel(name="sports", length=4.3, width=1.85, mass=1400.0, wheelbase=2.6, track=1.6,
                 max_drive_torque=1600.0, max_power=180_000.0, max_brake_torque=4800.0, tyre_friction=1.1,
                 drag_coefficient=0.45),
    VehicleModel(name="suv", length=4.9, width=1.95, mass=2100.0, wheelbase=2.9, track=1.7, height=0.9,
                 wheel_radius=0.37, max_drive_torque=1800.0, max_power=130_000.0, max_brake_torque=6000.0,
                 drag_coefficient=0.55),
)
"""Car models drawn per episode (the paper's Audi TT, Tesla, Mustang, ... played by four sizes)."""


def vehicle_model(name: str) -> VehicleModel:
    for model in VEHICLE_MODELS:
        if model.name == name:
            return model
    raise KeyError(f"unknown vehicle model {name!r}; valid: {', '.join(m.name for m in VEHICLE_MODELS)}")


class SimConfig(Frozen):
    """Time stepping: one control per tick, several physics sub-steps per tick."""

    tick: float = Field(0.05, gt=0.0, le=0.2, description="control period, s (the paper: 20 Hz)")
    physics_substeps: int = Field(3, ge=1, le=20, description="PyBullet steps per tick")
    gravity: float = Field(9.81, gt=0.0)

    @property
    def physics_dt(self) -> float:
        return self.tick / self.physics_substeps
