"""The generalisation experiments of paper Sec. 4.3 / Table 3 (flow, reconstruction, recognition)."""
