"""Pure numerical core: the tentacle model, forward insertion, SCP design (no web code)."""
