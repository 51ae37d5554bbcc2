"""unlight calibrate stage."""
