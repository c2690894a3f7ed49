"""The long-running coordinator: fleet state, the VOA pipeline, decisions, store, dispatcher."""
