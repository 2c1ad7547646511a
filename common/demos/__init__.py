"""Demonstrations: the collection protocol, MCAP episode files, datasets, human driving and decision inference."""
