"""Small utilities shared across packages (atomic file output, device choice)."""
