"""The safety companion: the paper's cascaded barrier QPs between a commander and the vehicle."""
