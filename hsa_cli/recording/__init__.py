"""Recordings: MCAP writer/reader and the CSV samples table."""
