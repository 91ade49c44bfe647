"""Realism tables that tests append to a scenario's TOML text: a wandering current and noisy sensors
(docs/realism.md)."""

REALISM = """
[current]
velocity = [0.2, 0.1, 0.0]
speed_sigma = 0.05
direction_sigma_deg = 5.0
seed = 3

[sensors]
dt = 0.05
velocity_sigma = [0.01, 0.01, 0.01, 0.1, 0.1, 0.1]
pose_sigma = [0.1, 0.1, 0.05, 0.2, 0.2, 0.5]
seed = 4
"""
