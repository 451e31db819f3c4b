"""AquaShield command line."""
