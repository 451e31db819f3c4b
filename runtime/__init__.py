"""Onboard runtime daemon (built by issue 6; nothing here yet)."""
