"""The control law, pure and sans I/O: state, nominal cascade, barriers, QPs, actuator sets, bridge, safety filter, barrier configuration, estimator."""
