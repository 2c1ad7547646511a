"""moddec command-line entry point."""
