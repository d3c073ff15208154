"""Shipped joystick mappings (TOML), one per device layout."""
