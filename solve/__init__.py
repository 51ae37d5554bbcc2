"""unlight solve stage."""
