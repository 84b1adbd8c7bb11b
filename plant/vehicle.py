"""The simulated vehicle without I/O: rigid body + actuators + autopilot + wind, stepped in ticks.

Time is an integer count of physics steps (t = n / physics_hz, never accumulated in floating
point), and a telemetry tick is every ``steps_per_tick`` steps.  Per physics step, in this order:
the autopilot's demand (rate loop with the true state), actuator saturation, one RK4 step with the
inputs held (plant/dynamics.py), ground contact.  Setpoints and commands reach the autopilot
between ticks in lockstep (plant/node.py), so they take effect at the next tick; in real time the
plant steps physics to the wall clock before it applies one (``advance_step``), so it acts from the
physics step it arrived in, as an autopilot's rate loop picks up a setpoint at its next cycle.
"""
from __future__ import annotations

import math

from . import actuators, dynamics, native_physics
from .autopilot import Autopilot
from .sensors import Sensors
from .wind import Wind

NAN = float("nan")


class Vehicle:
    def __init__(self, profile, initial: dynamics.State, *, physics_hz: float = 1000.0,
                 rate_hz: float = 250.0, seed: int = 1, noise_scale: float = 1.0, wind: Wind | None = None,
                 setpoint_timeout: float | None = None, dialect: str = "px4", airborne: bool | None = None,
                 offboard_warmup: float = 0.0):
        if not physics_hz > 0 or not rate_hz > 0 or rate_hz > physics_hz:
            raise ValueError(f"need 0 < rate_hz ({rate_hz}) <= physics_hz ({physics_hz})")
        self.profile = profile
        self.physics_hz = float(physics_hz)
        self.h = 1.0 / self.physics_hz
        self.steps_per_tick = max(1, round(physics_hz / rate_hz))
        self.rate_hz = self.physics_hz / self.steps_per_tick      # the rate actually published
        self.body = dynamics.Body.from_profile(profile)
        self._k = self.body.constants()
        self.actuator = actuators.from_profile(profile)
        self.state = dynamics.ground_contact(initial) if initial.z >= 0.0 else initial
        if airborne is None:
            airborne = self.state.z < 0.0
        self.autopilot = Autopilot(profile, setpoint_timeout=setpoint_timeout, dialect=dialect,
                                   airborne=airborne, offboard_warmup=offboard_warmup)
        self.sensors = Sensors(profile.noise.scaled(noise_scale), seed)
        self.wind = wind or Wind()
        self.steps = 0
        self.ticks = 0
        self.applied = (0.0, (0.0, 0.0, 0.0))    # F, τ over the last physics step
        self._fext = (0.0, 0.0, 0.0)               # the wind held over the current tick
        self._native = native_physics.native_plant(self)   # the compiled steps (None: not built, or not this plant)
        self._checked = None                       # the last state the compiled step found finite
        self.native_steps = 0

    def _native_steps(self, n: int, fext) -> bool:
        """n physics steps through the compiled path if it applies now (False: nothing done)."""
        if self._native is None:
            return False
        out = native_physics.run(self._native, self, n, fext)
        if out is None:
            return False
        s, F, tau, done, finite = out
        if done:
            self.state, self.applied = s, (F, tau)
            self.steps += done
            self.native_steps += done
            self._checked = s if finite else None
        for _ in range(n - done):          # the Python step raises where the compiled one stopped
            self._python_step(fext)
        return True

    @property
    def t(self) -> float:
        return self.steps / self.physics_hz

    @property
    def time_ms(self) -> int:
        """time_boot_ms of the current tick (sim time, floored to the millisecond)."""
        return int((self.steps * 1000) // self.physics_hz)

    @property
    def on_ground(self) -> bool:
        return self.state.z >= 0.0

    def step(self, fext=(0.0, 0.0, 0.0)) -> None:
        """One physics step under the external force fext (N, world)."""
        if not self._native_steps(1, fext):
            self._python_step(fext)

    def _python_step(self, fext) -> None:
        F, tau = self.autopilot.demand(self.state)
        F, tau = self.actuator.apply(F, tau)
        s = dynamics.rk4_step(self.state, self.h, F, tau, fext, self._k)
        if s.z >= 0.0:
            s = dynamics.ground_contact(s)
        self.state = s
        self.applied = (F, tau)
        self.steps += 1

    def advance_tick(self) -> str | None:
        """Step physics to the next telemetry tick; a STATUSTEXT-worthy message if the autopilot has one."""
        fext = self.wind.current()          # held over the tick (the gust updates per tick)
        n = self.steps_per_tick - self.steps % self.steps_per_tick
        if not self._native_steps(n, fext):
            step = self._python_step
            for _ in range(n):
                step(fext)
        return self._end_tick()

    def advance_step(self) -> tuple[bool, str | None]:
        """One physics step (real time: the plant steps to the wall clock, so a setpoint acts from the
        step it arrives in, not from the tick before it); (a tick ended, the autopilot's message)."""
        if self.steps % self.steps_per_tick == 0:
            self._fext = self.wind.current()
        self.step(self._fext)
        if self.steps % self.steps_per_tick:
            return False, None
        return True, self._end_tick()

    def _end_tick(self) -> str | None:
        self.ticks += 1
        self.wind.update(self.steps_per_tick * self.h)
        s = self.state
        if s is not self._checked and not all(math.isfinite(v) for v in s):
            raise FloatingPointError(f"state is not finite at t={self.t}: {s}")
        return self.autopilot.update(self.t, s)

    def last_command(self) -> tuple[float, float, float, float]:
        sp = self.autopilot.setpoint
        if sp is None:
            return (NAN, NAN, NAN, NAN)
        r = sp.commanded_rates()
        return (sp.thrust if sp.thrust_valid else NAN, r[0], r[1], r[2])
