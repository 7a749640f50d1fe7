"""Estimation cores (relative EKF, network maps): pure, fed by ranging events."""
