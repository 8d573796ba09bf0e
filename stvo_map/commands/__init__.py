"""Subcommands of the stvo-map CLI, one module each (see stvo_map.cli)."""
