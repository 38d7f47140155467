"""What a run leaves: the recorder, the MCAP and rerun sinks, the log channels, recovery of cut files."""
