"""Training CLI and algorithms (built by issue 4; nothing here yet)."""
