"""The run environment: instruction-set pinning, core contention, allocator, worker pools, progress."""
