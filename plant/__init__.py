"""The bundled quadrotor plant emulator: a MAVLink-speaking stand-in for an autopilot SITL."""
