"""Simulated ground robots: the robot model stepped in time, scenarios, the `voa robot` process."""
