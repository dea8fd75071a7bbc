"""Baseline networks and registration frameworks, each with an EP2T adapter."""
