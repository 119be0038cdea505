"""Datasets out of recordings: NumPy arrays (`vlnav export npz`) and LeRobot datasets (`vlnav export lerobot`)."""
