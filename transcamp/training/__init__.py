"""Training: window sampling, optimiser and schedule, DDP, RNG state, logs, and the loop itself."""
