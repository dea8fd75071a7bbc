"""The experiment protocol shared by every experiment: runs, the training engine, checkpoints, seeding, geometry."""
