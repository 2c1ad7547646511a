"""MCAP files: crash-safe writing, salvage of truncated files, clear errors on bad ones, and the
Foxglove-viewable channels shared by demonstrations and training recordings."""
