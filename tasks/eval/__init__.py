"""Evaluation: metrics, the calibrated paired statistics, power, evidence tables and figures."""
