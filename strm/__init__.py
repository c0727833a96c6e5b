"""Spatial Temporal Reasoning Models: vision-only localisation."""

__version__ = "0.1.0"
