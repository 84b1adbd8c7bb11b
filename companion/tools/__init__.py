"""Tools built on the law and the runtime: the fly pilot, identify, and the compositions with the plant (sim, demo, report, bench, campaign)."""
