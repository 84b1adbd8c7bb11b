"""Setpoints other than thrust + body rates, turned into the nominal rate command the filter makes safe (issue 15).

The safety filter works on thrust and body rates (design.md §3).  A commander that sends something else still
asks for one rate command per tick — the one the vehicle's own controllers would make of its setpoint on the
current state — so each kind is held as a *reference* and turned into that nominal on every state estimate:

* an attitude quaternion (SET_ATTITUDE_TARGET with the attitude valid): the vehicle's attitude P loop (the
  profile's ``attitude_loop.gain``, the loop the plant and PX4 fly a quaternion with,
  :func:`mavlink_msgs.attitude.attitude_error_rates`), valid body rates added as feed-forward, thrust as sent;
* a position, velocity or acceleration target (SET_POSITION_TARGET_LOCAL_NED / _GLOBAL_INT, resolved to LOCAL_NED
  by :func:`mavlink_msgs.position_target.resolve`): the paper's nominal cascade (nominal.py, paper §III-B) with the
  target as its reference — r̈_cmd = a_d + Kp(r_d − r) + Kd(v_d − v) — per axis: a position without a velocity is
  held (v_d = 0), a velocity alone is tracked without a position term (r_d = r), an acceleration alone is fed
  forward (v_d = v), an axis the target leaves out entirely is braked and held (v_d = 0, r_d = r).  Yaw: the
  target's, else held at the vehicle's yaw when the target arrived; a yaw rate is fed forward.

A nominal goes stale after the commander timeout, like a rate command (then the braking hold), except a
position-only target to an ArduPilot vehicle: ArduCopter flies those to the end and holds there (DroneKit's
``simple_goto`` sends one), so the companion holds that reference until the next setpoint (``persist``).

The vehicle then receives what the filter sends: thrust + body rates (SET_ATTITUDE_TARGET type_mask 128), which
PX4 flies in OFFBOARD and ArduCopter in GUIDED (GUID_OPTIONS bit 3), as for a rate commander.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from mavlink_msgs.attitude import Quat, attitude_error_rates, rotmat_to_quat
from mavlink_msgs.position_target import LocalReference
from mavlink_msgs.profile import Profile

from .nominal import RateCommand, nominal_command
from .state import Model, VehicleState
from .thrust import thrust_force

__all__ = ["AttitudeSetpoint", "ReferenceSetpoint", "nominal_of"]


@dataclass(frozen=True, slots=True)
class AttitudeSetpoint:
    """A quaternion target with normalised thrust; ``rates_ff`` the valid body rates (None: ignored)."""
    q: Quat
    thrust: float
    rates_ff: tuple[float | None, float | None, float | None]
    profile: Profile
    angle_boost: bool = False

    def command(self, state: VehicleState) -> RateCommand:
        p, q, r = attitude_error_rates(rotmat_to_quat(state.R), self.q, self.profile.attitude_gain)
        ff = tuple(0.0 if v is None else v for v in self.rates_ff)
        F = thrust_force(self.thrust, state.R[2][2], self.profile, self.angle_boost)
        return RateCommand(F, p + ff[0], q + ff[1], r + ff[2])


@dataclass(frozen=True, slots=True)
class ReferenceSetpoint:
    """A position/velocity/acceleration target as the nominal cascade's reference (module docstring)."""
    ref: LocalReference
    yaw_hold: float
    profile: Profile
    model: Model
    persist: bool = False     # held until replaced, not only for the nominal timeout (ArduCopter's position targets)

    def command(self, state: VehicleState) -> RateCommand:
        ref = self.ref
        r_d, v_d, a_d = [], [], []
        for i in range(3):
            p, v, a = ref.pos[i], ref.vel[i], ref.acc[i]
            r_d.append(p if p is not None else state.pos[i])
            if v is not None:
                v_d.append(v)
            elif p is None and a is not None:
                v_d.append(state.vel[i])        # acceleration alone: no velocity term
            else:
                v_d.append(0.0)                 # a position held, or an axis left out: braked
            a_d.append(a if a is not None else 0.0)
        R = state.R
        yaw_now = math.atan2(R[1][0], R[0][0])
        if ref.yaw is not None:
            yaw_d = ref.yaw
        elif ref.yaw_rate is not None:
            yaw_d = yaw_now                     # a yaw rate alone: no yaw term
        else:
            yaw_d = self.yaw_hold
        cmd = nominal_command(state, tuple(r_d), tuple(v_d), tuple(a_d), yaw_d, self.profile.control, self.model,
                              self.profile.actuator.thrust_max)
        if ref.yaw_rate is not None:
            cmd = RateCommand(cmd.F, cmd.p, cmd.q, cmd.r + ref.yaw_rate)
        return cmd


def nominal_of(setpoint, state: VehicleState) -> RateCommand:
    """The nominal rate command a held setpoint asks for at ``state`` (a RateCommand is its own)."""
    return setpoint if isinstance(setpoint, RateCommand) else setpoint.command(state)
