"""The helper drone: a SITL-style MAVLink vehicle and what the coordinator needs to fly it."""
