"""Reports over finished runs: the evidence tables, power, and the generated documents."""
