"""Discrete-event simulation of UWB swarms: clocks, radio medium, scenarios."""
