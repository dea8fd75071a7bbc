"""The experiments: E2P registration, the generalisation pairs (flow, reconstruction, recognition), worlds."""
