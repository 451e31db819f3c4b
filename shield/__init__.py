"""Interval-analysis verifier and shield index (built by issue 3; nothing here yet)."""
