"""Hardware-in-the-loop simulators that speak the daemon's real interfaces."""
