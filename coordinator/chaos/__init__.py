"""``voa chaos``: the whole fleet under random process faults, its invariants checked."""
