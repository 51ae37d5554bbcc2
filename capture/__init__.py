"""unlight capture stage."""
