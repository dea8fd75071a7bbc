"""Dataset readers for the real formats (MVSEC, VECtor, ECD, N-Caltech101, N-Cars) and the
E2P dataset construction (paper Sec. 3.3)."""
