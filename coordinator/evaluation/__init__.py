"""The paper's evaluation reproduced: runs, statistics, figures, model mismatch."""
