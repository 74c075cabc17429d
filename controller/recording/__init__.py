"""Trial recordings (MCAP): writer, recovery, reading back."""
