"""Drive simulator: a synthetic 2.5-D city, street-level renders and sensor logs.

It writes the same raw formats a real recording has (docs/data-format.md), so the
dataset pipeline cannot tell simulated drives from real ones.
"""
