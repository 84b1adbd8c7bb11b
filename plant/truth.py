"""The truth log: one CSV row per telemetry tick, the ground truth every safety claim is checked against.

Columns (SI, world NED, body FRD): time, true state, the thrust and torques the actuators applied
(after saturation) over the physics step that ended at ``t``, and the last SET_ATTITUDE_TARGET
received (normalised thrust and body rates; ``nan`` before the first one, and while a position target,
the newest setpoint then, is flown).  Floats are written with
``repr`` — the shortest string that reads back to the same double — so two runs compare byte for byte.
"""
from __future__ import annotations

HEADER = "t,x,y,z,vx,vy,vz,qw,qx,qy,qz,p,q,r,F,tau_x,tau_y,tau_z,cmd_thrust,cmd_p,cmd_q,cmd_r"


def row(t: float, s, F: float, tau, cmd) -> str:
    """``cmd`` = (thrust, p, q, r) of the last command."""
    vals = (t, *s, F, *tau, *cmd)
    return ",".join(repr(float(v)) for v in vals)


class TruthLog:
    def __init__(self, path: str):
        self.f = open(path, "w", buffering=1 << 16)
        self.f.write(HEADER + "\n")

    def write(self, t: float, s, F: float, tau, cmd) -> None:
        self.f.write(row(t, s, F, tau, cmd) + "\n")

    def close(self) -> None:
        self.f.close()
