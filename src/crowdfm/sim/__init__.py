"""Simulation: scenarios, the PEDSIM crowd, LiDAR, perception, global path, the world and the gymnasium env."""
