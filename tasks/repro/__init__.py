"""Reproducibility tools: per-operation kernel traces and their references."""
