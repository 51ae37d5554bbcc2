"""unlight sim stage."""
