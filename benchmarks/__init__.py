"""`just bench`: speed and memory figures measured side by side in one run (medians and ratios)."""
