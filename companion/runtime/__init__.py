"""The companion's flight path at run time: the sans-I/O core and its UDP shell (never imports plant)."""
