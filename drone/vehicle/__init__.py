"""The SITL-style MAVLink vehicle (`voa drone-sim`): copter model, parameters, telemetry, links."""
