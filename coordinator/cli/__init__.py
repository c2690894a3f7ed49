"""The `voa` command and its one-shot sub-commands (compute, aecd, map, demo, healthcheck)."""
