"""grainctl: a control daemon for granular-slope manipulation by leg excavation."""

__version__ = "0.1.0"
