"""Simulators that speak the station's real protocols, and the physics they share."""
