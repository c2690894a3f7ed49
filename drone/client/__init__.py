"""The ground side of MAVLink: the pilot that flies a vehicle, and the map-frame conversion."""
