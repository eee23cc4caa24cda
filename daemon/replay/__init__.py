"""Replay of recorded datasets through the core, and the metrics that judge the result."""
