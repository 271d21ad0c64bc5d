"""A small linear scenario shared by the tests of bad input and of the command line's
reliability (periodic MPC on an unstable 2-state plant, with box constraints)."""

from __future__ import annotations


def probe_scenario(duration: float = 2.0) -> str:
    """The scenario's TOML text, with ``[simulation] duration``."""
    return PROBE.replace("duration = 2.0", f"duration = {duration!r}")


PROBE = """
name = "probe"

[plant]
kind = "linear"
A = [[0.0, 1.0], [0.6, -0.3]]
B = [[0.0], [1.0]]

[constraints]
u_min = [-1.5]
u_max = [1.5]
x_min = [-3.0, -3.0]
x_max = [3.0, 3.0]

[cost]
Q = [[1, 0], [0, 1]]
R = [[0.1]]

[controller]
strategy = "periodic"
horizon = 2.0
delta = 0.2

[simulation]
x0 = [1.0, -0.5]
duration = 2.0
"""
