"""From VOA to a choice: feasibility of candidates, normalisation per path (spec §10), scores."""
