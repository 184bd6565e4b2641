"""Shared robot facts, the bottom layer: joint names, control tables, robot configs (shipped in
configs/ as package data), kinematics. Imports nothing above robotctl.errors."""
