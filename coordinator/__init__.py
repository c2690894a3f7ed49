"""The VOA fleet coordinator: the engine that values assistance and the service that acts on it."""
