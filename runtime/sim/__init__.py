"""Many sessions: the same session code as `run`, with simulated children, on one machine."""
