"""The robots' world model: motion (plans, noise), cost maps and the map files they come from."""
