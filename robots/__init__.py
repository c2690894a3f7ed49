"""Simulated ground robots and the motion model they share with the Monte Carlo validator."""
